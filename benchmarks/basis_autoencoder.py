r"""A non-linear 32-float code over a universal basis (issue 18): how low can it go?

`benchmarks/universal_basis.py` shows that a universal linear basis needs M ~ 200
functions to match per-material PCA at equal storage (Table 1's target), far more than
the k = 32 floats a texel may store. This probe asks whether a *non-linear* map closes
that gap: every texel is first projected onto the M leading functions of the universal
basis (least squares, exact for an orthonormal basis), and a small autoencoder squeezes
those M coefficients through k floats and back:

    c = B (y - mean)          (M coefficients; B: universal PCA basis of the training set)
    z = E(c)                  (k floats: what a texel stores)
    y_hat = mean + B^T D(z)

Because B is orthonormal, the squared error of y_hat is ||D(E(c)) - c||^2 plus the
basis' own residual, so the autoencoder trains on coefficient vectors alone, with no
decoder evaluation per pair: millions of texel-steps per CPU-minute. Scored exactly as
README Table 1 (`unibtf evaluate --metric table1`: the fixed Table 1 preprocessing,
every texel of each held-out material x its seeded 1,024 pairs), beside the basis'
own error at M (the autoencoder's floor) and the universal linear code at M = k.

This is a probe on one sampling (rings81: the basis is a table over its 6,561 pairs);
a codec built on it needs the basis as a function of the directions (the basis
decoder, `unibtf.model.basis_decoder`) to decode other pairs.

Example (about 15 minutes on 1 thread of a 2-core AVX2 machine):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/basis_autoencoder.py --db data/db \
        --out out/basis_autoencoder --basis-size 512 --latent-size 32 --minutes 8
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from universal_basis import (  # the script's own folder: on sys.path
    held_out_texels,
    markdown_table,
    score,
    training_matrix,
)


def training_coefficients(db: Path, pca, reference, m: int) -> np.ndarray:
    """Every training texel of ``db`` projected onto the first ``m`` basis rows:
    ``(T, m)`` float32, one material at a time (bounded memory)."""
    from unibtf.formats import open as open_btf
    from unibtf.synth import load_database

    out = []
    for e in load_database(db):
        if e.get("split") != "train":
            continue
        btf = open_btf(e["path"])
        flat = np.arange(btf.height * btf.width)
        v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)
        y = reference.forward(v).reshape(len(flat), -1)
        out.append(((y - pca.mean) @ pca.basis[:m].T).astype(np.float32))
    return np.concatenate(out)


def autoencoder(m: int, k: int, hidden: int, layers: int, decoder_hidden: int | None = None,
                decoder_layers: int | None = None):
    """Encoder m -> hidden^layers -> k and decoder k -> decoder_hidden^decoder_layers -> m
    (ReLU MLPs; the decoder's width and depth default to the encoder's)."""
    from torch import nn

    def mlp(a, b, hidden=hidden, layers=layers):
        dims = [a] + [hidden] * layers
        mods: list[nn.Module] = []
        for x, y in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(x, y), nn.ReLU()]
        return nn.Sequential(*mods, nn.Linear(dims[-1], b))

    return mlp(m, k), mlp(k, m, decoder_hidden or hidden,
                          layers if decoder_layers is None else decoder_layers)


def main(argv=None) -> int:
    """Fit the basis, train the coefficient autoencoder for the budget, score held-out."""
    import torch

    from unibtf.baselines.pca import fit_pca
    from unibtf.evaluate.report import TABLE1_PREPROCESSING

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, default=Path("data/db"))
    ap.add_argument("--out", type=Path, default=Path("out/basis_autoencoder"))
    ap.add_argument("--basis-size", type=int, default=512, help="M (default 512)")
    ap.add_argument("--latent-size", type=int, default=32, help="k (default 32)")
    ap.add_argument("--hidden", type=int, default=512, help="autoencoder width")
    ap.add_argument("--layers", type=int, default=2, help="hidden layers per half")
    ap.add_argument("--decoder-hidden", type=int, default=None,
                    help="the decoding half's width (default: --hidden); a renderer pays "
                         "for it at every evaluation, the encoding half only at encode time")
    ap.add_argument("--decoder-layers", type=int, default=None,
                    help="the decoding half's hidden layers (default: --layers)")
    ap.add_argument("--minutes", type=float, default=8.0, help="training CPU minutes")
    ap.add_argument("--fit-texels", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.manual_seed(args.seed)
    ref, m, k = TABLE1_PREPROCESSING, args.basis_size, args.latent_size
    t0 = time.process_time()
    y_fit, _ = training_matrix(args.db, args.fit_texels, args.seed, ref)
    pca = fit_pca(y_fit, m)
    del y_fit
    c_train = torch.from_numpy(training_coefficients(args.db, pca, ref, m))
    scale = float(c_train.std())
    print(f"basis M = {m}, {c_train.shape[0]} training texels, "
          f"{time.process_time() - t0:.0f} CPU s", flush=True)
    enc, dec = autoencoder(m, k, args.hidden, args.layers, args.decoder_hidden,
                           args.decoder_layers)
    params = [*enc.parameters(), *dec.parameters()]
    opt = torch.optim.Adam(params, lr=1e-3)
    budget = args.minutes * 60.0
    t_train, step, batch = time.process_time(), 0, 512
    g = torch.Generator().manual_seed(args.seed)
    while time.process_time() - t_train < budget:
        frac = (time.process_time() - t_train) / budget
        for group in opt.param_groups:
            group["lr"] = 1e-3 * (0.02 + 0.98 * 0.5 * (1.0 + np.cos(np.pi * frac)))
        idx = torch.randint(0, c_train.shape[0], (batch,), generator=g)
        c = c_train[idx] / scale
        loss = ((dec(enc(c)) - c) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % 2000 == 0:
            print(f"step {step} loss {float(loss.detach()):.5f}", flush=True)
    train_s = time.process_time() - t_train
    rows: dict[str, dict[str, float]] = {}
    names = []
    for name, y3, pairs in held_out_texels(args.db, ref):
        names.append(name)
        shape = y3.shape
        y = y3.reshape(len(y3), -1)
        c = (y - pca.mean) @ pca.basis.T
        with torch.no_grad():
            ct = torch.from_numpy(c.astype(np.float32)) / scale
            c_ae = (dec(enc(ct)) * scale).double().numpy()
        for label, coeffs, basis in (
                (f"universal linear, M = k = {k}", c[:, :k], pca.basis[:k]),
                (f"universal basis alone, M = {m} (the floor)", c, pca.basis),
                (f"autoencoder k = {k} over M = {m}", c_ae, pca.basis)):
            y_hat = pca.mean + coeffs @ basis
            rows.setdefault(label, {})[name] = score(y.reshape(shape), y_hat.reshape(shape),
                                                     pairs)
        print(name, {a: round(b[name], 1) for a, b in rows.items()}, flush=True)
    table = markdown_table("code", rows, names)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "basis_autoencoder.md").write_text(table + "\n")
    (args.out / "basis_autoencoder.json").write_text(json.dumps({
        "rows": rows, "materials": names, "basis_size": m, "latent_size": k,
        "hidden": args.hidden, "layers": args.layers,
        "decoder_hidden": args.decoder_hidden or args.hidden,
        "decoder_layers": args.layers if args.decoder_layers is None else args.decoder_layers,
        "steps": step, "batch": batch,
        "train_cpu_seconds": round(train_s, 1), "training_texels": int(c_train.shape[0]),
        "final_loss": float(loss.detach()), "machine": platform.processor() or platform.machine()},
        indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
