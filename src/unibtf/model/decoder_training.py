"""The decoder's training loss and its gradient in one chunked pass (float32 CPU).

`decoder_l1_loss(decoder, latents, light_s, view_s, targets, normaliser)` is
``sum |decoder(latent_b, l, v) - target| / normaliser`` over B ABRDFs x L pairs, the
loss of every training step; it is where a CPU step spends ~80 % of its FLOPs. Plain
autograd runs the 5-layer MLP forward over all B x L rows, stores every activation
(B x L x 106 x 4 layers, far beyond the caches), then runs the backward over them with
106-wide (unaligned) GEMMs. Here the forward *and* the backward of the decoder run
together, a few ABRDFs at a time, on activations that stay in cache. Two
implementations of the pass:

- native (the default on the CPU where `unibtf.model.native` loads): the torch operator
  ``unibtf::decoder_loss`` (C++), one ABRDF's rows (`NATIVE_TRAIN_CHUNK`) at a time per
  thread, forward storing each activation in L2, then the loss gradient (L1's sign or
  the square's 2 d) and the backward through the same buffers; the ABRDFs split over
  torch's intra-op threads, each with its own gradient sums, added in part order; its
  gradients reach autograd through the operator's registered backward;
- torch (``native=False``, or without the native kernels): per chunk of `TRAIN_CHUNK`
  rows, forward through the zero-padded weights of `Decoder._fast_weights` (106 -> 112,
  exact zeros; `relu_layers`, oneDNN's linear with the ReLU fused), the L1 loss and its
  sign gradient, then the backward through the same buffers (``threshold_backward`` for
  ReLU), the weight gradients accumulated with ``addmm`` into padded accumulators;
  torch's intra-op threads parallelise each chunk's kernels; optionally (``workers`` >
  1) the ABRDFs are split over Python threads with single-threaded kernels and their
  own accumulators (`row_threads`), summed in a fixed order. Inside a training step the
  intra-op default measured faster at 2 threads (0.58 vs 0.54 of the old `torch.mm`
  roofline, n = 6,561): the encoder's OpenMP workers, still spinning after its last
  parallel region, compete with the Python threads.

Both split the first layer as z W1z^T + [s(l), s(v)] W1lv^T: the latent part is the same
for every row of an ABRDF, so it is computed once per ABRDF ([nb, k] @ [k, h']) and
broadcast onto the rows' 4-input part; no [rows, k + 4] input is assembled (measured
0.14 vs 0.63 ms per 4,096-row chunk at 2 threads, input assembly included). Its
gradients follow: the latent gradient is (row sums of dH1 per ABRDF) @ W1z, dW1z is
z^T @ (those row sums), dW1lv is [s(l), s(v)]^T @ dH1.

The gradients are computed in the forward and handed to autograd (the torch pass: by a
custom ``Function``; the native one: by the operator's registered formula), whose
backward scales them by the incoming gradient, so the encoder, the
angular MLP, DDP's hooks and the optimiser see ordinary ``.grad`` values. Same loss and
gradients as autograd through `Decoder._forward_reference` to float rounding (tested).
Other devices, dtypes, tracing and double backward use the reference.

Both passes take the L1 and the squared loss (``loss="l2"``, the ``cpu`` recipe's).
Decoders whose directions enter through another encoding than the stereographic one
(`unibtf.model.decoder.DIRECTION_ENCODINGS`) take the torch pass: the encoding's
features are computed once for all rows and stand in for [s(l), s(v)] in the first
layer's direction part.

Chunk sizes: ``benchmarks/bench_train_step.py --sweep`` (rows per chunk, both passes).
"""

from __future__ import annotations

import torch

from ..errors import UnibtfError
from .decoder import Decoder, hidden_buffers, relu_layers, require_stereographic
from .native import MAX_LAYERS, NativeKernels, native_kernels, native_unavailable_reason
from .row_threads import run_row_parts, split_bounds

__all__ = ["decoder_l1_loss", "TRAIN_CHUNK", "NATIVE_TRAIN_CHUNK"]

TRAIN_CHUNK = 4096
"""Target rows (ABRDFs x pairs) per chunk of the torch fused pass (16 ABRDFs of the `cpu`
recipe; measured: `benchmarks/bench_train_step.py --sweep`)."""

NATIVE_TRAIN_CHUNK = 256
"""Target rows per chunk of the native fused pass, in each thread (one ABRDF of the `cpu`
recipe: its four activations, output, sign and two gradient buffers, ~0.8 MiB at 256
rows, stay within one core's 1 MiB L2; measured best or equal among 256..2,048 at 1 and
2 threads: `benchmarks/bench_train_step.py --sweep`)."""

_threshold_backward = torch.ops.aten.threshold_backward.grad_input


def decoder_l1_loss(decoder: Decoder, latents: torch.Tensor, light_s: torch.Tensor,
                    view_s: torch.Tensor, targets: torch.Tensor, normaliser: float,
                    chunk: int | None = None, workers: int | None = None,
                    native: bool | None = None, loss: str = "l1") -> torch.Tensor:
    """latents [B, k]; light_s, view_s [B, L, 2]; targets [B, L, 3] (preprocessed) ->
    scalar ``sum |pred - target| / normaliser`` (``loss="l2"``: ``sum (pred - target)^2 /
    normaliser``), differentiable in latents and the decoder's parameters.

    ``native`` None (default): the native kernels' fused pass where they load, False: the
    torch fused pass, True: require the native one (RuntimeError where unavailable).
    ``workers``: native, the row parts on the OpenMP runtime's threads (Python threads
    where the kernels were built without OpenMP; default: torch's intra-op thread
    count); torch, Python threads with single-threaded kernels (default 1: intra-op
    threads instead). ``chunk``: rows per chunk (`NATIVE_TRAIN_CHUNK` /
    `TRAIN_CHUNK`)."""
    if loss not in ("l1", "l2"):
        raise UnibtfError(f"decoder loss must be 'l1' or 'l2', got {loss!r}")
    params = [p for layer in decoder.linear_layers() for p in (layer.weight, layer.bias)]
    if not (torch.is_grad_enabled()
            and (latents.requires_grad or any(p.requires_grad for p in params))):
        return _l1(decoder, latents, light_s, view_s, targets, normaliser, loss)  # no grads
    if native and getattr(decoder, "kind", "mlp") != "mlp":  # no fused pass of the basis kind
        require_stereographic(decoder, "the native training pass")
    if not _fused_applies(decoder, latents, light_s, view_s, targets):
        return reference_decoder_l1_loss(decoder, latents, light_s, view_s, targets,
                                         normaliser, loss)
    plain = decoder.direction_encoding == "stereographic"
    if native and not plain:  # the native pass: stereographic inputs only
        require_stereographic(decoder, "the native training pass")
    fits = native or len(decoder.linear_layers()) <= MAX_LAYERS  # deeper: the torch pass
    kernels = native_kernels() if native is not False and plain and fits else None
    if native and kernels is None:
        raise RuntimeError(f"native decoder kernels unavailable: {native_unavailable_reason()}")
    if kernels is not None:
        return _native_loss(kernels, decoder, latents, light_s, view_s, targets, normaliser,
                            chunk, workers, loss)
    return _FusedDecoderL1.apply(decoder, latents, light_s, view_s, targets,
                                 float(normaliser), chunk, workers, loss, *params)


def reference_decoder_l1_loss(decoder: Decoder, latents, light_s, view_s, targets,
                              normaliser: float, loss: str = "l1") -> torch.Tensor:
    """The same loss through plain autograd (what the fused pass is tested against)."""
    return _l1(decoder._forward_reference, latents, light_s, view_s, targets, normaliser,
               loss)


def _l1(decode, latents, light_s, view_s, targets, normaliser: float,
        loss: str = "l1") -> torch.Tensor:
    b, l = targets.shape[:2]
    k = latents.shape[1]
    grid = getattr(getattr(decode, "__self__", decode), "grid", None)  # the basis decoder
    if grid is not None:
        pred = grid(latents, light_s, view_s)
    else:
        pred = decode(latents[:, None, :].expand(b, l, k).reshape(b * l, k),
                      light_s.reshape(b * l, 2), view_s.reshape(b * l, 2))
    d = pred.view(b, l, 3) - targets
    return (d.abs().sum() if loss == "l1" else (d * d).sum()) / normaliser


def _fused_applies(decoder: Decoder, *inputs: torch.Tensor) -> bool:
    if getattr(decoder, "kind", "mlp") != "mlp":  # the basis decoder: autograd
        return False
    if torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling():
        return False
    w = decoder.net[0].weight
    if w.device.type != "cpu" or w.dtype != torch.float32:
        return False
    return all(t.device == w.device and t.dtype == torch.float32 for t in inputs)


class _FusedDecoderL1(torch.autograd.Function):
    @staticmethod
    def forward(ctx, decoder, latents, light_s, view_s, targets, normaliser, chunk, workers,
                kind, *params):
        loss, grads = _loss_and_gradients(decoder, latents.detach(), light_s, view_s,
                                          targets, chunk, workers, kind)
        scale = 1.0 / normaliser
        for g in grads:
            g.mul_(scale)
        ctx.save_for_backward(*grads)
        return latents.new_tensor(loss * scale)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_loss):
        g_latents, *g_params = ctx.saved_tensors
        return (None, g_latents * grad_loss, None, None, None, None, None, None, None,
                *[g * grad_loss for g in g_params])


def _loss_and_gradients(decoder: Decoder, latents, light_s, view_s, targets, chunk, workers,
                        kind: str = "l1"):
    """(sum |pred - target| (or its square), [d latents, dW1, db1, ..., dW5, db5]) unscaled."""
    b, l = targets.shape[:2]
    dirs = torch.cat([light_s, view_s], dim=-1) if decoder.direction_encoding == \
        "stereographic" else decoder.direction_features(light_s, view_s)  # [B, L, F]
    weights = decoder._fast_weights(cached=False)  # padded copies of this step's weights
    chunk = int(chunk or TRAIN_CHUNK)
    workers = 1 if workers is None else int(workers)
    per = max(1, chunk // l)  # ABRDFs per chunk (L > chunk: one ABRDF, rows split)
    parts = max(1, min(workers, b // per))
    results = run_row_parts(
        lambda a, e: _rows_pass(weights, latents[a:e], dirs[a:e], targets[a:e], chunk, kind),
        split_bounds(b, parts))
    loss = sum(r[0] for r in results)
    g_latents = torch.cat([r[1] for r in results])  # [B, k]
    acc = results[0][2]
    for r in results[1:]:
        for a, g in zip(acc, r[2]):
            a.add_(g)
    grads = [g_latents]
    layers = decoder.linear_layers()
    for i, layer in enumerate(layers):
        o, k = layer.weight.shape
        dw, db = acc[2 * i], acc[2 * i + 1]
        if i == len(layers) - 1:  # accumulated as [3, in'] and [3, 1]
            grads += [dw[:, :k].contiguous(), db[:, 0].contiguous()]
        else:  # accumulated as W^T [in', out'] and [out']
            grads += [dw[:k, :o].T.contiguous(), db[:o].contiguous()]
    return loss, grads


def _native_loss(kernels: NativeKernels, decoder: Decoder, latents, light_s, view_s, targets,
                 normaliser: float, chunk, workers, loss: str) -> torch.Tensor:
    """The loss through the native operator ``unibtf::decoder_loss`` (its gradients come
    with its registered autograd formula): the ABRDFs split into one contiguous part per
    worker thread, each with its own gradient sums, added in a fixed order."""
    b, l = targets.shape[:2]
    lin = decoder.linear_layers()
    chunk = int(chunk or NATIVE_TRAIN_CHUNK)
    workers = torch.get_num_threads() if workers is None else max(1, int(workers))
    parts = max(1, min(workers, b // max(1, chunk // l)))
    return kernels.decoder_loss(latents, light_s, view_s, targets,
                                [layer.weight for layer in lin], [layer.bias for layer in lin],
                                normaliser, loss, chunk, parts)


def _rows_pass(weights, latents, dirs, targets, chunk, kind="l1"):
    """Forward + backward for ABRDFs latents [b, k] x L pairs with direction inputs dirs
    [b, L, F], in this thread."""
    b, l = targets.shape[:2]
    k = latents.shape[1]
    dev = latents.device
    hidden = weights[:-1]
    w_out, b_out = weights[-1]  # [3, in'], [3, 1]
    w1_t, b1 = hidden[0][:2]  # [k + 4, h'], [h']
    w1z_t, w1lv_t = w1_t[:k], w1_t[k:]  # latent rows [k, h'], direction rows [F, h']
    acc = []
    for wt, bias, _ in hidden:
        acc += [torch.zeros_like(wt), torch.zeros_like(bias)]
    acc += [torch.zeros_like(w_out), torch.zeros_like(b_out)]
    g_latents = latents.new_zeros((b, k))
    whole = l <= chunk  # chunks of whole ABRDFs; else one ABRDF's rows in chunks
    per = max(1, chunk // l)  # ABRDFs per chunk
    rows = per * l if whole else chunk
    f32 = dict(dtype=torch.float32, device=dev)
    f = dirs.shape[-1]
    lv = torch.empty((rows, f), **f32)  # [c, F]: s(light), s(view) or their features
    h1 = torch.empty((rows, w1_t.shape[1]), **f32)  # [c, h'] first hidden layer
    acts = hidden_buffers(hidden[1:], rows, dev)  # [c, h'] or None (oneDNN allocates)
    grad_a = torch.empty_like(h1)
    grad_b = torch.empty_like(h1)
    pred_t = torch.empty((3, rows), **f32)
    sign_t = torch.empty((3, rows), **f32)
    loss = 0.0
    for a in range(0, b, per):
        e = min(b, a + per)
        if whole:
            spans = [(a, e, 0, l)]
        else:
            spans = [(a, e, s, min(l, s + rows)) for s in range(0, l, rows)]
        for a0, e0, s0, s1 in spans:
            nb, nl = e0 - a0, s1 - s0
            c = nb * nl
            lvi = lv[:c]
            lvi.view(nb, nl, f).copy_(dirs[a0:e0, s0:s1])
            # layer 1 = ReLU(z W1z^T + b1 + [s(l), s(v)] W1lv^T): the latent part is the
            # same for all rows of an ABRDF, computed once per ABRDF, not per row
            z_part = torch.addmm(b1, latents[a0:e0], w1z_t)  # [nb, h']
            h = h1[:c]
            torch.mm(lvi, w1lv_t, out=h)
            h.view(nb, nl, -1).add_(z_part[:, None, :])
            h.relu_()
            layer_out = [h] + relu_layers(h, hidden[1:], acts)
            h = layer_out[-1]
            pt = pred_t[:, :c]
            torch.addmm(b_out, w_out, h.T, out=pt)  # [3, c]
            tgt = targets[a0:e0, s0:s1].reshape(c, 3).T  # [3, c]
            pt.sub_(tgt)
            st = sign_t[:, :c]
            if kind == "l1":
                loss += float(pt.abs().sum())
                torch.sign(pt, out=st)
            else:  # squared: d/dpred (pred - target)^2 = 2 (pred - target)
                loss += float((pt * pt).sum())
                torch.mul(pt, 2.0, out=st)
            # output layer: dW [3, in'] += sign @ h; db += row sums; dh = sign^T @ W
            acc[-2].addmm_(st, h)
            acc[-1].add_(st.sum(dim=1, keepdim=True))
            g = grad_a[:c]
            torch.mm(st.T, w_out, out=g)
            spare = grad_b
            for i in range(len(hidden) - 1, 0, -1):
                _threshold_backward(g, layer_out[i], 0.0, grad_input=g)  # ReLU'
                acc[2 * i].addmm_(layer_out[i - 1].T, g)  # dW^T [in', out'] += h_prev^T @ g
                acc[2 * i + 1].add_(g.sum(dim=0))
                g_prev = spare[:c]
                torch.mm(g, hidden[i][2], out=g_prev)  # [c, in'] = g @ W
                spare, g = g, g_prev
            _threshold_backward(g, layer_out[0], 0.0, grad_input=g)  # layer 1's ReLU'
            # the latent part's gradients are per-ABRDF sums over its rows of g
            rows_sum = g.view(nb, nl, -1).sum(dim=1)  # [nb, h']
            acc[0][:k].addmm_(latents[a0:e0].T, rows_sum)  # dW1z^T
            acc[0][k:].addmm_(lvi.T, g)  # dW1lv^T [F, h'] += directions^T @ g
            acc[1].add_(rows_sum.sum(dim=0))
            g_latents[a0:e0].addmm_(rows_sum, w1z_t.T)  # d latent_b = rows_sum_b @ W1z
    return loss, g_latents, acc
