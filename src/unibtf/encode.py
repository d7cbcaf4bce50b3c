"""encode_btf / decode_latents: whole materials to latent maps and back, streaming.

`encode_btf` computes the angular weights once per material (one angular-MLP pass over
the sampling's pairs), then streams texels through pooling and the encoder head in
chunks, so peak memory depends on the chunk size, not on H x W. `decode_latents`
decodes an (H, W, k) latent map at one (light, view) pair, or per pixel directions.
"""

from __future__ import annotations

import numpy as np
import torch

from .btf import Btf
from .errors import UnibtfError
from .preprocess import check_values

__all__ = ["encode_btf", "decode_latents"]


def _progress(iterable, total, desc, enabled):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="chunk")


@torch.inference_mode()
def encode_btf(codec, btf: Btf, chunk_texels: int | None = None, pairs=None,
               progress: bool = False, clamp_negative: bool = True) -> np.ndarray:
    """Encode every texel of ``btf`` -> ``(H, W, k)`` float32 latent maps.

    ``pairs``: optional pair indices (a subset of the sampling) the encoder sees, e.g.
    a random 10% for the paper's fast path (Fig. 7). ``chunk_texels`` defaults to a
    size that keeps one chunk's values near 64 MiB.
    """
    sampling = btf.sampling
    idx = None if pairs is None else np.asarray(pairs, dtype=np.int64)
    light = sampling.light if idx is None else sampling.light[idx]
    view = sampling.view if idx is None else sampling.view[idx]
    n = len(light)
    if n == 0:
        raise UnibtfError("cannot encode from zero pairs")
    if chunk_texels is None:
        chunk_texels = int(max(64, min(16384, (64 << 20) // (len(sampling) * 3 * 4))))
    device = codec.device
    weights = codec.angular_weights(codec.direction_inputs(light, view, device))  # [n, 3, m]
    out = np.empty((btf.height * btf.width, codec.latent_size), dtype=np.float32)
    total = (btf.height * btf.width + chunk_texels - 1) // chunk_texels
    for chunk in _progress(btf.iter_chunks(chunk_texels), total, f"encode {btf.name or 'btf'}",
                           progress):
        vals = chunk.values if idx is None else chunk.values[:, idx]
        v = torch.from_numpy(np.ascontiguousarray(vals)).to(device)
        v = check_values(v, f"texels {chunk.flat[0]}..{chunk.flat[-1]} of {btf.name or 'the BTF'}",
                         clamp_negative=clamp_negative)
        z = codec.encode_preprocessed(codec.preprocess(v), weights)
        out[chunk.flat[0]:chunk.flat[-1] + 1] = z.cpu().numpy()
    return out.reshape(btf.height, btf.width, codec.latent_size)


@torch.inference_mode()
def decode_latents(codec, latents: np.ndarray, light, view, chunk: int = 65536) -> np.ndarray:
    """Decode ``(H, W, k)`` latent maps -> ``(H, W, 3)`` linear RGB.

    ``light``/``view``: one unit vector ``(3,)`` each for the whole map, or per-pixel
    ``(H, W, 3)`` arrays.
    """
    latents = np.asarray(latents, dtype=np.float32)
    if latents.ndim != 3 or latents.shape[2] != codec.latent_size:
        raise UnibtfError(f"latent maps must be (H, W, {codec.latent_size}), got {latents.shape}")
    h, w, k = latents.shape
    light = np.broadcast_to(np.asarray(light, dtype=np.float32), (h, w, 3)).reshape(-1, 3)
    view = np.broadcast_to(np.asarray(view, dtype=np.float32), (h, w, 3)).reshape(-1, 3)
    rgb = codec.decode(latents.reshape(-1, k), np.ascontiguousarray(light),
                       np.ascontiguousarray(view), chunk=chunk)
    return rgb.reshape(h, w, 3)
