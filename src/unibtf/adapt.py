"""Material-adapted codecs: a universal decoder's output layer refitted to one material.

Beyond the paper (issue 18; docs/method.md, "Adapting the universal basis to a material";
measured in docs/accuracy.md, "Session 10"). A universal codec with a linear basis decoder
(``decoder_kind="basis"``, ``basis_size`` 0) decodes a texel as

    y(l, v) = A phi(l, v)          phi = [the basis MLP's last hidden layer, 1]  (H + 1)

with A [3, H + 1] = the output layer weighed by the texel's M coefficients. The universal
code reaches only the A of that M-dimensional family; every A of the 3 (H + 1) dimensional
feature span decodes just as cheaply. `adapt_material` stores a material at q floats per
texel in closed form, with no training:

1. every texel's A: the universal encoder's (its M coefficients), then the least-squares
   correction in the feature span at the texel's measured pairs, with a ridge towards the
   universal A (so that few pairs stay well posed): the material's generalised
   cross-validation choice (`_gcv_ridge`, one pass over 4,096 seeded texels), capped by
   the pair-count rule `feature_ridge` (the step after pools the texels, which GCV's
   per-texel view does not see, so uncapped it over-shrinks; docs/accuracy.md,
   "Session 11");
2. the material's principal subspace of those A in the metric of the decoded values
   at every pair of its sampling, G = (1 / n) sum phi phi^T per channel (the top q
   eigenvectors of L^T S L, G = L L^T, S their covariance): A ~ A_0 + sum_i z_i A_i, the
   decoded values' least-squares optimum among rank-q affine codes of the A, z whitened
   scores (unit variance per channel, as the shipped latents). When the fit sees only
   some of the pairs, G is still taken at all of them (the features need only the
   directions): the subspace is chosen for the values the codec will decode, which
   measured lower at every fraction of the pairs than G at the fitted pairs alone
   (docs/accuracy.md, "Session 14": 215.2 against 218.0 at 10 %);
3. the fold: A_0 and sqrt(q) A_i become the output layer of a basis decoder of q + 1
   functions (the decoder scales by 1 / sqrt(q)).

With ``reads_layers`` N > 1 (``encode --adapt-layers N``; docs/method.md, "An output layer
that reads more layers") phi is the last N hidden layers concatenated (N H + 1), and the
adapted decoder's later hidden layers widen to carry the earlier ones to its output layer
exactly (`unibtf.model.basis_decoder.hidden_widths`; `_carry`).

The result is an ordinary `UniversalCodec` of k = q (a linear basis decoder, the
projection encoder), so every consumer runs it unchanged: the native kernels, ONNX,
GLSL, the material package and viewer, the Mitsuba plugin. Its hidden layers are the
universal model's; the material's own part is the output layer, 3 (q + 1) (H + 1) floats
(16,002 at q = 32 over a 160-wide basis MLP: 0.1 floats per texel of a 400 x 400
material), stored beside the latents (``unibtf encode --adapt``; ``unibtf evaluate
--adapt`` scores it). Cost: one pass over the material (the universal encoder plus a
[n, H + 1] GEMM per chunk) and one over at most 4,096 of its texels for the ridge, memory
3 (H + 1) floats per texel, and one 3 (H + 1) square symmetric eigenproblem (an SVD of the
texels where they are fewer; and one
H + 1 square for the ridge); the basis MLP runs once over every pair of the sampling (G's
pairs), the fitted ones taken from those rows.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .btf import Btf
from .errors import UnibtfError
from .preprocess import check_values

__all__ = ["AdaptReport", "adapt_material", "adapted_head_floats", "check_adaptable",
           "feature_ridge", "is_adaptable"]


def feature_ridge(features: int, pairs: int) -> float:
    """The feature-span correction's ridge, relative to G's mean eigenvalue, for
    ``features`` = H + 1 weights per channel fitted at ``pairs`` pairs:
    ``(features / pairs)^2 / 6``. Negligible where the pairs determine the weights, the
    universal codec's A where they do not: on Table 1's materials from the shipped k = 128
    (H + 1 = 161) the best ridge measured 1e-4 at all 6,561 pairs, 1e-2 at 10 % and
    0.1-1 at 1 % (docs/accuracy.md, "Session 10"), which this rule gives."""
    return (features / max(1, pairs)) ** 2 / 6.0
GRAM_JITTER = 1e-9
"""Relative jitter on G before its Cholesky factor (dead hidden units at the pairs)."""


@dataclass
class AdaptReport:
    """What `adapt_material` did."""

    latent_size: int
    """q, the adapted codec's latent size."""
    universal_latent_size: int
    """M, the universal codec's."""
    explained: float
    """Fraction of the texels' decoded variance (the A's, in G's metric) the q directions
    keep."""
    head_floats: int
    """Floats of the adapted output layer (the material's own part of the decoder)."""
    pairs: int
    """Pairs the fit and the metric were taken at."""
    reads_layers: int
    """Hidden layers the adapted output layer reads."""
    seconds: float
    """Wall time of the whole adaptation."""

    def to_dict(self) -> dict:
        """JSON-ready."""
        return dataclasses.asdict(self)


def adapted_head_floats(codec, latent_size: int | None = None,
                        reads_layers: int | None = None) -> int:
    """Floats of a linear basis codec's output layer adapted to ``latent_size`` = q
    (default: the codec's own k): the part `adapt_material` makes per material, the weights
    and biases of 3 (q + 1) outputs on the hidden units it reads, the last N =
    ``reads_layers`` hidden layers (default: what the codec's own output layer reads). Where
    N > 1 the adapted decoder holds it factored through its carrying layers
    (`unibtf.model.basis_decoder.hidden_widths`), in about as many floats."""
    q = codec.latent_size if latent_size is None else int(latent_size)
    reads = codec.config.decoder_reads_layers if reads_layers is None else int(reads_layers)
    return 3 * (q + 1) * (codec.config.decoder_hidden * reads + 1)


def _not_adaptable(config) -> str | None:
    """Why a codec of this `CodecConfig` cannot be adapted, or None."""
    if config.decoder_kind != "basis" or config.basis_size:
        return ("adapting needs a codec whose decoder is linear in its latent (decoder_kind "
                "'basis' with basis_size 0: the shipped weights'); this one is not")
    if config.encoder_kind != "projection":
        return ("adapting needs a codec with the projection encoder (encoder_kind "
                "'projection': the shipped weights')")
    return None


def is_adaptable(config) -> bool:
    """Whether a codec of this `CodecConfig` can be adapted: a basis decoder linear in its
    latent (``basis_size`` 0) and the projection encoder (the shipped weights')."""
    return _not_adaptable(config) is None


def check_adaptable(codec) -> None:
    """Raise `UnibtfError` unless ``codec`` can be adapted (`is_adaptable`), naming why."""
    why = _not_adaptable(codec.config)
    if why:
        raise UnibtfError(why)


def _features(decoder, light_s: torch.Tensor, view_s: torch.Tensor,
              reads_layers: int | None = None) -> torch.Tensor:
    """phi [n, F] float64 at the pairs: the hidden layers the adapted output layer reads
    and 1. ``reads_layers`` None: what ``decoder``'s own output layer reads (its last
    hidden layer, F = H + 1); N: its last N hidden layers concatenated, earliest first
    (F = N H + 1: the order of `unibtf.model.basis_decoder.hidden_widths`' widest layer),
    from a decoder whose output layer reads one."""
    from .model.decoder import direction_features

    x = direction_features(light_s, view_s, decoder.direction_encoding,
                           decoder.direction_frequencies)
    if reads_layers is None:
        phi = decoder.net[:-1](x).double()
    else:
        hidden = []
        for module in decoder.net[:-1]:
            x = module(x)
            if isinstance(module, torch.nn.ReLU):
                hidden.append(x)
        phi = torch.cat(hidden[len(hidden) - reads_layers:], 1).double()
    return torch.cat([phi, torch.ones(phi.shape[0], 1, dtype=phi.dtype, device=phi.device)], 1)


GCV_GRID = tuple(float(r) for r in np.logspace(-6, 1, 29))
"""The ridges (relative to G's mean eigenvalue) the default choice (`_gcv_ridge`) is made
among."""
GCV_TEXELS = 4096
"""Seeded texels the choice is measured on (all of a smaller material)."""


def _gcv_ridge(gram: torch.Tensor, phi: torch.Tensor, fit, texels: int, chunk: int) -> float:
    """The ridge of `GCV_GRID` minimising the generalised cross-validation score of the
    texels' feature-span corrections (each texel's residual after its universal A, fitted
    by ridge regression on the shared features phi), summed over `GCV_TEXELS` seeded
    texels and RGB: GCV = (RSS / n) / (1 - df / n)^2, df = sum_i g_i / (g_i + lambda), with
    G = U diag(g) U^T, so that one pass over the texels (the residual's norm and its
    coordinates beta = U^T phi^T r / n) gives the score of every ridge."""
    n = phi.shape[0]
    g, vecs = torch.linalg.eigh(gram)
    g = g.clamp_min(0.0)
    mean_eig = float(g.mean())
    proj = (vecs.T @ phi.T) / n  # [H + 1, n]
    rng = np.random.default_rng(0)
    flat_all = np.sort(rng.choice(texels, min(GCV_TEXELS, texels), replace=False))
    rr = 0.0
    bsq = torch.zeros(len(g), dtype=torch.float64)
    for s in range(0, len(flat_all), chunk):
        _, r = fit(flat_all[s:s + chunk])  # [B, n, 3]
        rr += float(r.square().sum()) / n
        bsq += torch.einsum("hn,bnc->bch", proj, r).square().sum((0, 1))
    best, best_score = GCV_GRID[0], math.inf
    for rel in GCV_GRID:
        lam = rel * mean_eig
        rss = rr - float((bsq * (2.0 / (g + lam) - g / (g + lam) ** 2)).sum())
        dof = float((g / (g + lam)).sum())
        if dof >= n:
            continue
        score = rss / (1.0 - dof / n) ** 2
        if score < best_score:
            best, best_score = rel, score
    return best


def _principal_directions(u: np.ndarray, mean: torch.Tensor, q: int):
    """The covariance of the rows of ``u`` [T, D] (their ``mean`` removed): its eigenvalues,
    descending, and its top ``q`` eigenvectors [D, q], float64. From the D x D covariance,
    accumulated in blocks (bounded memory), or, where there are fewer texels than
    dimensions (a small material, or an output layer reading several layers), from the
    SVD of the centred texels (T x D: the same subspace, without a D x D eigenproblem)."""
    texels, dims = u.shape
    if texels < dims:
        _, sv, vh = torch.linalg.svd(torch.from_numpy(u).double() - mean, full_matrices=False)
        return sv.square() / texels, vh[:q].T
    cov = torch.zeros((dims, dims), dtype=torch.float64)
    for s in range(0, texels, 16384):  # float64 in blocks: bounded memory
        block = torch.from_numpy(u[s:s + 16384]).double() - mean
        cov += block.T @ block
    cov /= texels
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    return evals.flip(0).clamp_min(0.0), evecs.flip(1)[:, :q]


def _carry(universal, wide, state: dict, out_weight: torch.Tensor, width: int,
           reads: int) -> torch.Tensor:
    """Write into ``state`` the carrying hidden layers of ``wide`` (an adapted decoder whose
    output layer reads the last ``reads`` hidden layers of ``universal``, each ``width``
    units: `unibtf.model.basis_decoder.hidden_widths`) and return its output layer's
    weights, given them on the concatenated layers (``out_weight`` [3 (q + 1), reads
    width] float64). Each earlier layer's part W_b is carried by an identity block, or,
    where `carried_width` is narrower, as the projection V^T of its SVD W_b = U S V^T and
    its negation, read back by [U S, -U S]."""
    from .model.basis_decoder import carried_width, carry_layer

    layers = len(universal.net) // 2
    first = layers - reads  # the first hidden layer the output reads
    c = carried_width(width, out_weight.shape[0] // 3 - 1)
    columns = []
    for j in range(first + 1, layers):  # hidden layer j carries layer j - 1
        part = out_weight[:, (j - 1 - first) * width:(j - first) * width]
        if c == width:
            block, cols = torch.eye(width, dtype=torch.float64), part
        else:
            u, sv, vh = torch.linalg.svd(part, full_matrices=False)
            block = torch.cat([vh[:c // 2], -vh[:c // 2]])
            us = u[:, :c // 2] * sv[:c // 2]
            cols = torch.cat([us, -us], 1)
        layer = carry_layer(universal.net[2 * j], wide.net[2 * j].in_features, block)
        state[f"decoder.net.{2 * j}.weight"] = layer.weight.detach().clone()
        state[f"decoder.net.{2 * j}.bias"] = layer.bias.detach().clone()
        columns.append(cols)
    return torch.cat([*columns, out_weight[:, (reads - 1) * width:]], 1)


@torch.no_grad()
def adapt_material(codec, btf: Btf, latent_size: int, pairs=None,
                   chunk_texels: int | None = None, progress: bool = False,
                   ridge: float | str | None = None, reads_layers: int = 1):
    """The universal ``codec`` adapted to ``btf`` at ``latent_size`` = q floats per texel
    (module docstring), fitted at ``pairs`` (pair indices; default every measured pair);
    ``ridge``: the feature-span correction's, relative to G's mean eigenvalue (default:
    the material's generalised cross-validation choice `_gcv_ridge`, capped by the
    pair-count rule `feature_ridge`; ``"rule"``: the rule alone). ``reads_layers`` N: the
    adapted output layer reads the universal decoder's last N hidden layers (its features
    phi are theirs, the universal A is zero on the earlier ones; the adapted codec has
    ``CodecConfig.decoder_reads_layers`` N; docs/method.md, "An output layer that reads
    more layers").
    Returns (adapted codec, latent maps (H, W, q) float32, `AdaptReport`)."""
    from .model.codec import UniversalCodec
    from .sampling import stereographic

    check_adaptable(codec)
    t0 = time.perf_counter()
    dec = codec.decoder.eval()
    m = codec.latent_size
    reads = int(reads_layers)
    own = codec.config.decoder_reads_layers
    if reads != own and own != 1:
        raise UnibtfError(f"this codec's output layer already reads {own} hidden layers: adapt "
                          f"it at {own}, or adapt the universal codec it came from")
    if not 1 <= reads <= codec.config.decoder_layers:
        raise UnibtfError(f"the adapted output layer can read 1 to "
                          f"{codec.config.decoder_layers} hidden layers of this codec, got "
                          f"{reads_layers}")
    if own > 1:  # its carried units were sized for its own k: another q must fit them
        from .model.basis_decoder import hidden_widths

        widths = [layer.out_features for layer in dec.linear_layers()[:-1]]
        c = codec.config
        if hidden_widths(c.decoder_hidden, c.decoder_layers, own, int(latent_size)) != widths:
            raise UnibtfError(f"this codec's output layer reads {own} hidden layers through "
                              f"units sized for k = {codec.latent_size} (hidden widths "
                              f"{widths}); adapt at k = {latent_size} from the universal codec "
                              f"it came from")
    universal_width = dec.net[-1].weight.shape[1]  # what the universal output layer reads
    hidden = universal_width * (reads if own == 1 else 1)
    dims = 3 * (hidden + 1)
    q = int(latent_size)
    texels = btf.height * btf.width
    if not 1 <= q <= min(dims, texels - 1):
        raise UnibtfError(f"adapted latent size must be in [1, {min(dims, texels - 1)}] (the "
                          f"decoder's feature span and the material's texels), got {latent_size}")
    idx, light, view = btf.sampling.directions_at(pairs, btf.name or "the BTF")
    n = len(light)
    device = codec.device
    # the features at every pair of the sampling (step 2's metric), and at the fitted ones
    everywhere = _features(dec, *(torch.as_tensor(stereographic(d), dtype=torch.float32,
                                                  device=device)
                                  for d in (btf.sampling.light, btf.sampling.view)),
                           None if reads == own else reads).cpu()
    phi = everywhere if idx is None else everywhere[torch.from_numpy(idx)]  # [n, H + 1]
    gram = phi.T @ phi / n
    mean_eig = float(torch.trace(gram)) / len(gram)
    eye = torch.eye(len(gram), dtype=torch.float64)
    last = dec.net[-1]
    head = torch.zeros((m + 1, 3, hidden + 1), dtype=torch.float64)  # zero on carried layers
    head[..., hidden - universal_width:] = torch.cat(
        [last.weight, last.bias[:, None]], 1).double().cpu().view(m + 1, 3, -1)
    head[1:] /= math.sqrt(m)  # A = head[0] + sum_j c_j head[1 + j]
    weights = codec.angular_weights(codec.direction_inputs(light, view, device))
    chunk = chunk_texels or max(16, min(4096, (64 << 20) // max(1, n * 3 * 8)))

    def fit(flat: np.ndarray):
        """The texels' universal A [B, 3, H + 1] and its residual at the pairs [B, n, 3]."""
        v = torch.tensor(btf.read_flat(flat, idx), dtype=torch.float32, device=device)
        v = check_values(v, f"texels {flat[0]}..{flat[-1]} of {btf.name or 'the BTF'}")
        y = codec.preprocess(v)  # [B, n, 3]
        c = codec.encode_preprocessed(y, weights).double().cpu()  # [B, M]
        a = head[0][None] + torch.einsum("bj,jch->bch", c, head[1:])  # [B, 3, H + 1]
        return a, y.double().cpu() - torch.einsum("nh,bch->bnc", phi, a)

    if ridge is None:
        rule = "gcv, capped by feature_ridge"
        ridge = min(_gcv_ridge(gram, phi, fit, texels, chunk), feature_ridge(hidden + 1, n))
    elif ridge == "rule":
        rule, ridge = "feature_ridge", feature_ridge(hidden + 1, n)
    elif isinstance(ridge, str):
        raise UnibtfError(f"ridge must be a number, 'rule' or None, got {ridge!r}")
    else:
        rule, ridge = "given", float(ridge)
    correction = torch.linalg.solve(gram + ridge * mean_eig * eye, phi.T / n)  # [H+1, n]
    metric, metric_mean = gram, mean_eig  # step 2's G: the decoded values at every pair
    if idx is not None:
        metric = everywhere.T @ everywhere / len(everywhere)
        metric_mean = float(torch.trace(metric)) / len(metric)
    chol = torch.linalg.cholesky(metric + GRAM_JITTER * metric_mean * eye)  # G = L L^T
    u = np.empty((texels, dims), np.float32)  # every texel's A in metric coordinates
    starts = range(0, texels, chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=f"adapt {btf.name or 'btf'}", unit="chunk")
    for s in starts:
        flat = np.arange(s, min(texels, s + chunk), dtype=np.int64)
        a, residual = fit(flat)
        a = a + torch.einsum("hn,bnc->bch", correction, residual)
        u[flat] = torch.einsum("bch,hk->bck", a, chol).reshape(len(flat), dims).numpy()
    mean = torch.from_numpy(u.mean(0, dtype=np.float64))
    lam, vecs = _principal_directions(u, mean, q)
    total = float(lam.sum())
    explained = float(lam[:q].sum()) / total if total > 0 else 1.0
    scale = lam[:q].clamp_min(1e-12 * max(total, 1e-300)).sqrt()  # [q]
    latents = np.empty((texels, q), np.float32)  # unit variance per channel
    for s in range(0, texels, 16384):
        block = torch.from_numpy(u[s:s + 16384]).double() - mean
        latents[s:s + 16384] = ((block @ vecs) / scale).float().numpy()
    # back from metric coordinates (u = A L per channel): A^T = L^-T u^T
    rows = torch.cat([mean[None], math.sqrt(q) * (vecs * scale).T])  # [q + 1, D]
    rows = rows.view(q + 1, 3, hidden + 1)
    coords = torch.linalg.solve_triangular(chol.T, rows.reshape(-1, hidden + 1).T, upper=True)
    coords = coords.T.reshape(q + 1, 3, hidden + 1)
    adapted = UniversalCodec(dataclasses.replace(codec.config, latent_size=q,
                                                 decoder_reads_layers=reads),
                             codec.preprocessing)
    state = {k: t.clone() for k, t in codec.state_dict().items()}
    key = f"decoder.net.{len(dec.net) - 1}"
    out_weight = coords[..., :hidden].reshape(3 * (q + 1), hidden)
    if reads != own:  # carry the earlier layers the output reads to it (exact; hidden_widths)
        out_weight = _carry(dec, adapted.decoder, state, out_weight, universal_width, reads)
    state[f"{key}.weight"] = out_weight.float()
    state[f"{key}.bias"] = coords[..., hidden].reshape(-1).float()
    adapted.load_state_dict(state)
    adapted.training_record = {
        "adapted": {"universal": str(getattr(codec, "source_path", "in-memory")),
                    "universal_latent_size": m, "latent_size": q, "explained": explained,
                    "material": btf.name, "texels": texels, "pairs": n,
                    "feature_ridge": ridge, "ridge_rule": rule, "reads_layers": reads},
        "universal_training": dict(codec.training_record),
    }
    report = AdaptReport(latent_size=q, universal_latent_size=m, explained=explained,
                         head_floats=adapted_head_floats(adapted), pairs=n, reads_layers=reads,
                         seconds=time.perf_counter() - t0)
    return adapted.to(device).eval(), latents.reshape(btf.height, btf.width, q), report
