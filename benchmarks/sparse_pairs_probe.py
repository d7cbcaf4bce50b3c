r"""Where the adapted codec's error from a random 10 % of the pairs comes from, and what a
learned prior on each texel's fit buys (issue 18's "10 % of the pairs within 1.25x";
docs/accuracy.md, "Session 17").

``split``: each held-out material adapted twice, from every pair and from a seeded 10 %
(`unibtf.adapt.adapt_material`'s steps 1 and 2 rebuilt here, so that their parts can be
swapped): the rank-q subspace of one with the texels' fits of the other, and the fits
without the rank cut, scored as README Table 1. It separates the subspace's share of the
10 % penalty from the per-texel fits'.

``prior``: step 1's ridge towards the universal A replaced by a Gaussian prior on the
texels' output-layer weights A learned from the training materials: their A fitted at
every pair (``--prior-texels`` seeded texels of each training material of ``--prior-db``),
mean and covariance in the 3 (H + 1) weights (channels coupled), and each held-out
texel's A the posterior mean given its 10 % of the pairs under noise variance sigma^2
(``--noise``, preprocessed units; a grid). ``"residual"``: the prior is on A minus the
universal encoder's A; ``"weights"``: on A itself (the universal encoder not used). Then
step 2's rank-q cut as shipped.

Examples (1 thread; 3-6 minutes each on the 2-core AVX-512 machine of session 17):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sparse_pairs_probe.py split
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sparse_pairs_probe.py prior \
        --noise 0.005 0.01 0.02 --prior-texels 512
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from adapt_probes import materials, write_probe

FRACTION = 0.1
"""The fraction of the pairs the sparse fits see (issue 18's target)."""


class Fitter:
    """`adapt_material`'s pieces for one universal codec, exposed: the texels' universal and
    ridge-corrected A at some pairs, the rank-q cut in the metric of every pair, scoring."""

    def __init__(self, codec, q: int):
        dec = codec.decoder.eval()
        self.codec, self.dec, self.q = codec, dec, q
        m = codec.latent_size
        last = dec.net[-1]
        self.h1 = last.weight.shape[1] + 1
        self.head = torch.cat([last.weight, last.bias[:, None]], 1).double().view(m + 1, 3, -1)
        self.head[1:] /= math.sqrt(m)

    def features(self, light_s, view_s) -> torch.Tensor:
        """phi [n, H + 1] at stereographic pairs."""
        from unibtf.adapt import _features

        return _features(self.dec, light_s, view_s)

    def everywhere(self, btf) -> torch.Tensor:
        """phi at every pair of ``btf``'s sampling."""
        from unibtf.sampling import stereographic

        return self.features(*(torch.as_tensor(stereographic(d), dtype=torch.float32)
                               for d in (btf.sampling.light, btf.sampling.view)))

    def fit(self, btf, idx, flat, every, ridge=None):
        """(universal A, corrected A [T, 3, H + 1], residual after the universal A at the
        pairs [T, n, 3], phi at the pairs) of texels ``flat`` fitted at pairs ``idx``."""
        from unibtf.adapt import _gcv_ridge, feature_ridge

        _, light, view = btf.sampling.directions_at(idx, "the probe")
        phi = every if idx is None else every[torch.from_numpy(idx)]
        n = len(phi)
        codec = self.codec
        weights = codec.angular_weights(codec.direction_inputs(light, view, codec.device))
        y = codec.preprocess(torch.tensor(btf.read_flat(flat, idx), dtype=torch.float32))
        c = codec.encode_preprocessed(y, weights).double()
        a_u = self.head[0][None] + torch.einsum("bj,jch->bch", c, self.head[1:])
        r = y.double() - torch.einsum("nh,bch->bnc", phi, a_u)
        gram = phi.T @ phi / n
        mean_eig = float(torch.trace(gram)) / len(gram)
        if ridge is None:
            ridge = min(_gcv_ridge(gram, phi, lambda f: (None, r[np.searchsorted(flat, f)]),
                                   len(flat), 4096), feature_ridge(self.h1, n))
        eye = torch.eye(self.h1, dtype=torch.float64)
        correction = torch.linalg.solve(gram + ridge * mean_eig * eye, phi.T / n)
        return a_u, a_u + torch.einsum("hn,bnc->bch", correction, r), r, phi

    def metric_factor(self, every) -> torch.Tensor:
        """L, G = L L^T: step 2's metric at every pair (``every``: phi there)."""
        from unibtf.adapt import GRAM_JITTER

        g = every.T @ every / len(every)
        mean = float(torch.trace(g)) / len(g)
        return torch.linalg.cholesky(g + GRAM_JITTER * mean * torch.eye(self.h1,
                                                                         dtype=torch.float64))

    def subspace(self, a, chol):
        """(mean, top-q directions) of the texels' A in metric coordinates."""
        u = torch.einsum("bch,hk->bck", a, chol).reshape(len(a), -1)
        mean = u.mean(0)
        cov = (u - mean).T @ (u - mean) / len(u)
        return mean, torch.linalg.eigh(cov)[1].flip(1)[:, :self.q]

    def cut(self, a, chol, space=None):
        """The A of ``a`` cut to ``space`` (default: their own rank-q subspace)."""
        mean, vecs = space or self.subspace(a, chol)
        u = torch.einsum("bch,hk->bck", a, chol).reshape(len(a), -1)
        u = mean + ((u - mean) @ vecs) @ vecs.T
        back = torch.linalg.solve_triangular(chol.T, u.reshape(-1, self.h1).T, upper=True)
        return back.T.reshape(len(a), 3, self.h1)

    def held_out(self, db: Path):
        """Per held-out material of ``db``: (Btf, Table 1's texels, their values, Table 1's
        pairs stereographic (ls, vs), phi at every pair, step 2's metric factor, every
        texel, the seeded 10 % of the pairs)."""
        from unibtf.evaluate.methods import stereo_pairs

        for btf, flat, pairs, y_true in materials(db):
            every = self.everywhere(btf)
            yield (btf, flat, y_true, *stereo_pairs(btf.sampling, pairs), every,
                   self.metric_factor(every), np.arange(btf.height * btf.width),
                   btf.sampling.random_subset_indices(fraction=FRACTION, rng=0))

    def score(self, a, flat_eval, ls, vs, y_true) -> float:
        """MSE x 1e4 of the A of texels ``flat_eval`` at Table 1's pairs."""
        y = torch.einsum("ph,bch->bpc", self.features(ls, vs), a[flat_eval]).numpy()
        return float(np.mean((y - y_true) ** 2) * 1e4)


@torch.no_grad()
def probe_split(codec, db: Path, q: int) -> dict:
    """The subspace of one fit with the texels of the other, per material."""
    f = Fitter(codec, q)
    rows: dict[str, dict[str, float]] = {}
    for btf, flat, y_true, ls, vs, every, chol, texels, idx in f.held_out(db):
        uni_all, full, _, _ = f.fit(btf, None, texels, every)
        uni_sub, sub, _, _ = f.fit(btf, idx, texels, every)
        s_full, s_sub = f.subspace(full, chol), f.subspace(sub, chol)
        found = {
            "every pair (the shipped 100 %)": f.cut(full, chol, s_full),
            "10 % (the shipped 10 %)": f.cut(sub, chol, s_sub),
            "10 % fits in every pair's subspace": f.cut(sub, chol, s_full),
            "every pair's fits in the 10 % subspace": f.cut(full, chol, s_sub),
            "every pair, no rank cut": full, "10 %, no rank cut": sub,
            "universal code, every pair": uni_all, "universal code, 10 %": uni_sub}
        for key, a in found.items():
            rows.setdefault(key, {})[btf.name] = f.score(a, flat, ls, vs, y_true)
        print(btf.name, {k: round(v[btf.name], 1) for k, v in rows.items()}, flush=True)
    return rows


def training_prior(f: Fitter, prior_db: Path, texels: int):
    """Mean and covariance of the training materials' A (and of A minus the universal
    A) fitted at every pair, ``texels`` seeded texels each."""
    from unibtf.evaluate.report import open_material

    rng = np.random.default_rng(0)
    weights, residuals = [], []
    for entry in json.loads((prior_db / "database.json").read_text()):
        if entry["split"] != "train":
            continue
        btf = open_material(prior_db / entry["file"])
        flat = np.sort(rng.choice(btf.height * btf.width, min(texels, btf.height * btf.width),
                                  replace=False))
        a_u, a, _, _ = f.fit(btf, None, flat, f.everywhere(btf), ridge=1e-3)
        weights.append(a.reshape(len(flat), -1))
        residuals.append((a - a_u).reshape(len(flat), -1))
    out = {}
    for name, x in (("weights", torch.cat(weights)), ("residual", torch.cat(residuals))):
        mean = x.mean(0)
        cov = (x - mean).T @ (x - mean) / len(x)
        ev, vecs = torch.linalg.eigh(cov)
        ev = ev.clamp_min(1e-6 * float(ev.max()))
        out[name] = (mean, (vecs / ev) @ vecs.T)  # mean, precision
    print(f"prior from {len(x)} training texels", flush=True)
    return out


@torch.no_grad()
def probe_prior(codec, db: Path, q: int, prior_db: Path, texels: int,
                noises: list[float]) -> dict:
    """The shipped 10 % fit beside the posterior means under each learned prior."""
    f = Fitter(codec, q)
    priors = training_prior(f, prior_db, texels)
    rows: dict[str, dict[str, float]] = {}
    for btf, flat, y_true, ls, vs, every, chol, texels_all, idx in f.held_out(db):
        a_u, a, r, phi = f.fit(btf, idx, texels_all, every)
        rows.setdefault("10 %, shipped (ridge towards the universal A)", {})[btf.name] = \
            f.score(f.cut(a, chol), flat, ls, vs, y_true)
        g = phi.T @ phi
        values = r + torch.einsum("nh,bch->bnc", phi, a_u)
        for name, (mean, precision) in priors.items():
            start = (a_u if name == "residual" else torch.zeros_like(a_u)) + mean.view(3, -1)
            rest = values - torch.einsum("nh,bch->bnc", phi, start)
            rhs = torch.einsum("nh,bnc->bch", phi, rest).reshape(len(rest), -1)
            for noise in noises:
                normal = torch.block_diag(g, g, g) + noise * precision
                post = start + torch.linalg.solve(normal, rhs.T).T.reshape(start.shape)
                rows.setdefault(f"10 %, prior on the {name}, sigma^2 {noise:g}", {})[
                    btf.name] = f.score(f.cut(post, chol), flat, ls, vs, y_true)
        print(btf.name, {k: round(v[btf.name], 1) for k, v in rows.items()}, flush=True)
    return rows


def main(argv=None) -> int:
    """Run one probe, print and write its table."""
    from unibtf.model.codec import load_codec

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("probe", choices=["split", "prior"])
    ap.add_argument("--db", type=Path, default=Path("data/db"), help="database folder")
    ap.add_argument("--model", default=None, help="universal codec (default: the shipped "
                                                  "one of --latent-size)")
    ap.add_argument("--latent-size", type=int, default=256)
    ap.add_argument("--adapt", type=int, default=32, metavar="Q")
    ap.add_argument("--prior-db", type=Path, default=None,
                    help="prior: the database whose training split the prior is learned on "
                         "(default --db)")
    ap.add_argument("--prior-texels", type=int, default=192,
                    help="prior: seeded texels per training material")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.005, 0.01, 0.02])
    ap.add_argument("--out", type=Path, default=Path("out/sparse_pairs_probe"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    codec = load_codec(args.model, args.latent_size).eval()
    if args.probe == "split":
        rows = probe_split(codec, args.db, args.adapt)
    else:
        rows = probe_prior(codec, args.db, args.adapt, args.prior_db or args.db,
                           args.prior_texels, args.noise)
    write_probe(args.out, args.probe, rows, {
        "model": str(getattr(codec, "source_path", args.model)), "adapt": args.adapt})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
