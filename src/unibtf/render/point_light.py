"""Our own direct-lighting renderer: one shape, one light, one camera (`SceneSpec`).

`render_point_light(codec, latents, scene)` renders the neural material: camera rays
(`SceneSpec.camera_rays`) are intersected with the plane or the cylinder of `scene.py`,
each hit gets its uv (times the tiling) and its local frame (z = normal, x = texture u,
y = bitangent), the light and view directions go into that frame, latents are looked
up bilinearly (`lookup_bilinear`; with ``mip=True`` trilinearly from the latent pyramid
of `unibtf.render.texture`, the level chosen from the pixel footprint measured with ray
differentials), decoded in batches, and scaled by ``I / r^2`` (point light) or ``E``
(directional light). The light cosine is inside the BTF value (scene.py), so nothing
else multiplies it. Pixels whose light or view lies below the local horizon are 0
(a one-sided material, as the Mitsuba plugin's front-side BSDF); pixels that hit
nothing are the background.

`render_btf_reference(btf, scene)` renders the same scene from the ORIGINAL measured
BTF: per pixel the ``neighbours`` measured pairs nearest to the local (light, view)
(largest ``light . l + view . v``, the criterion of `Sampling.nearest_pair`) are
blended with inverse-distance (Shepard) weights ``1 / (d + 1e-3)^2``, ``d = 2 - light . l
- view . v``; ``neighbours=1`` is plain nearest-pair lookup. Texels are sampled
bilinearly with repeat wrap at the same texel positions as the latent lookup (no
mipmapping: the measured data has no pyramid). The pair search is a chunked top-k over
all pairs on torch tensors, never a per-pixel loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ParameterError, UnibtfError
from .scene import SceneSpec
from .texture import build_pyramid, lookup_bilinear, lookup_trilinear, mip_level

__all__ = ["SurfaceHits", "intersect_scene", "shade_directions", "render_point_light",
           "render_btf_reference", "REFERENCE_NEIGHBOURS"]

REFERENCE_NEIGHBOURS = 4
"""Measured pairs blended per pixel by `render_btf_reference` by default."""

# |dP/du| and |dP/dv| of each shape's parameterisation (scene.py), for ray differentials.
_DPDU = {"plane": 2.0, "cylinder": 2.0 * np.pi}
_DPDV = {"plane": 2.0, "cylinder": 2.0}


@dataclass
class SurfaceHits:
    """Where the camera rays of a scene hit its shape; arrays over the N hit pixels."""

    mask: np.ndarray
    """(H, W) bool: the ray hit the shape."""
    position: np.ndarray
    """(N, 3) world hit points."""
    uv: np.ndarray
    """(N, 2) texture coordinates before tiling."""
    normal: np.ndarray
    """(N, 3) outward unit normals (z of the local frame)."""
    tangent: np.ndarray
    """(N, 3) unit tangents along +u (x of the local frame)."""
    bitangent: np.ndarray
    """(N, 3) unit bitangents along +v (y of the local frame)."""
    ray_dir: np.ndarray
    """(N, 3) unit camera ray directions."""
    footprint_uv: np.ndarray
    """(N, 2, 2) uv change per pixel step in x (row 0) and y (row 1), before tiling."""


def _intersect_plane(o, d):
    """o, d (..., 3) -> t (...), inf where missed."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[..., 2] / d[..., 2]
    p = o + t[..., None] * d
    ok = np.isfinite(t) & (t > 1e-9) & (np.abs(p[..., 0]) <= 1) & (np.abs(p[..., 1]) <= 1)
    return np.where(ok, t, np.inf)


def _intersect_cylinder(o, d):
    """Open cylinder x^2 + z^2 = 1, |y| <= 1: nearest hit (outside or inside wall)."""
    a = d[..., 0] ** 2 + d[..., 2] ** 2
    b = 2 * (o[..., 0] * d[..., 0] + o[..., 2] * d[..., 2])
    c = o[..., 0] ** 2 + o[..., 2] ** 2 - 1
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0))
        roots = np.stack([(-b - sq) / (2 * a), (-b + sq) / (2 * a)])  # (2, ...)
    y = o[..., 1] + roots * d[..., 1]
    ok = (disc >= 0) & (a > 1e-12) & np.isfinite(roots) & (roots > 1e-9) & (np.abs(y) <= 1)
    t = np.where(ok, roots, np.inf)
    return t.min(axis=0)


def _frame(shape: str, p: np.ndarray):
    """Hit points (N, 3) -> uv (N, 2), normal, tangent, bitangent (N, 3) each."""
    n = p.shape[0]
    if shape == "plane":
        uv = np.stack([(p[:, 0] + 1) / 2, (p[:, 1] + 1) / 2], axis=1)
        normal = np.tile([0.0, 0.0, 1.0], (n, 1))
        tangent = np.tile([1.0, 0.0, 0.0], (n, 1))
    else:  # cylinder: position (sin phi, y, cos phi)
        phi = np.arctan2(p[:, 0], p[:, 2])
        uv = np.stack([np.mod(phi / (2 * np.pi), 1.0), (p[:, 1] + 1) / 2], axis=1)
        normal = np.stack([np.sin(phi), np.zeros(n), np.cos(phi)], axis=1)
        tangent = np.stack([np.cos(phi), np.zeros(n), -np.sin(phi)], axis=1)
    bitangent = np.cross(normal, tangent)
    return uv, normal, tangent, bitangent


def _neighbour_rays(origins, dirs, axis):
    """The ray one pixel further along ``axis`` (1 = x, 0 = y), extrapolated at the edge."""
    diff_o = np.diff(origins, axis=axis)
    diff_d = np.diff(dirs, axis=axis)
    last = [slice(None)] * 3
    last[axis] = slice(-1, None)
    diff_o = np.concatenate([diff_o, diff_o[tuple(last)]], axis=axis)
    diff_d = np.concatenate([diff_d, diff_d[tuple(last)]], axis=axis)
    return origins + diff_o, dirs + diff_d


def intersect_scene(scene: SceneSpec) -> SurfaceHits:
    """Intersect the camera rays of ``scene`` with its shape (plane or cylinder)."""
    if scene.shape not in _DPDU:
        raise ParameterError("engine", f"the builtin renderer draws 'plane' and 'cylinder'; "
                             f"shape {scene.shape!r} needs {ParameterError.NAME} mitsuba")
    origins, dirs = scene.camera_rays()  # (H, W, 3) each
    hit_fn = _intersect_plane if scene.shape == "plane" else _intersect_cylinder
    t = hit_fn(origins, dirs)  # (H, W)
    mask = np.isfinite(t)
    o, d, th = origins[mask], dirs[mask], t[mask]
    p = o + th[:, None] * d  # (N, 3)
    uv, normal, tangent, bitangent = _frame(scene.shape, p)
    # Ray differentials (Igehy 1999): intersect the neighbouring pixels' rays with the
    # tangent plane at p; the offset projected on the tangent and bitangent, divided by
    # |dP/du| and |dP/dv|, is the uv change per pixel.
    foot = np.empty((p.shape[0], 2, 2))
    for row, axis in ((0, 1), (1, 0)):
        o2, d2 = _neighbour_rays(origins, dirs, axis)
        o2, d2 = o2[mask], d2[mask]
        denom = np.einsum("ij,ij->i", d2, normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            t2 = np.einsum("ij,ij->i", p - o2, normal) / denom
        dp = o2 + t2[:, None] * d2 - p
        dp = np.where(np.isfinite(dp), dp, 1e6)  # grazing: huge footprint -> coarsest level
        foot[:, row, 0] = np.einsum("ij,ij->i", dp, tangent) / _DPDU[scene.shape]
        foot[:, row, 1] = np.einsum("ij,ij->i", dp, bitangent) / _DPDV[scene.shape]
    return SurfaceHits(mask, p, uv, normal, tangent, bitangent, d, foot)


def shade_directions(scene: SceneSpec, hits: SurfaceHits):
    """Local light and view directions and the light's scale per hit.

    Returns ``light (N, 3)``, ``view (N, 3)`` unit vectors in the local frame (z = normal,
    x = u), ``scale (N,)`` (``I / r^2`` or ``E``) and ``lit (N,)`` bool (both directions
    above the local horizon).
    """
    lt = scene.light
    if lt.kind == "point":
        to_light = np.asarray(lt.position, dtype=np.float64) - hits.position  # (N, 3)
        r2 = np.einsum("ij,ij->i", to_light, to_light)
        to_light = to_light / np.sqrt(r2)[:, None]
        scale = lt.intensity / r2
    else:
        d = np.asarray(lt.direction, dtype=np.float64)
        to_light = np.broadcast_to(d / np.linalg.norm(d), hits.position.shape)
        scale = np.full(hits.position.shape[0], float(lt.intensity))
    to_view = -hits.ray_dir
    frame = np.stack([hits.tangent, hits.bitangent, hits.normal], axis=1)  # (N, 3, 3) rows
    light = np.einsum("nij,nj->ni", frame, to_light)
    view = np.einsum("nij,nj->ni", frame, to_view)
    lit = (light[:, 2] > 1e-6) & (view[:, 2] > 1e-6)
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    return light, view, scale, lit


def _texel_footprint(hits: SurfaceHits, tiling, height: int, width: int) -> np.ndarray:
    """Pixel footprint in texels of the finest level: (N,) (the longer pixel axis)."""
    f = hits.footprint_uv * np.asarray(tiling, dtype=np.float64)  # (N, 2, 2) uv per pixel
    f = f * np.array([width, height], dtype=np.float64)  # texels per pixel step
    return np.sqrt(np.max(np.sum(f * f, axis=2), axis=1))


def _image(scene: SceneSpec, hits: SurfaceHits, values_hit: np.ndarray) -> np.ndarray:
    img = np.empty((scene.height, scene.width, 3), dtype=np.float32)
    img[:] = np.asarray(scene.background, dtype=np.float32)
    img[hits.mask] = values_hit
    return img


def render_point_light(codec, latents, scene: SceneSpec, mip: bool = True,
                       pyramid=None, batch: int = 65536, mip_filter: str = "box") -> np.ndarray:
    """Render ``scene`` with the neural material ``latents`` (H, W, k) -> (H, W, 3) linear.

    ``mip``: trilinear lookup in the latent pyramid (built here with ``mip_filter``, or
    pass a prebuilt ``pyramid``: a list of (H_l, W_l, k) maps, finest first), the level
    from the pixel footprint; otherwise bilinear at the finest level. Decoding runs in
    batches of ``batch`` pixels through ``codec.decode``.
    """
    lat = np.asarray(latents, dtype=np.float32)
    if lat.ndim != 3 or lat.shape[2] != codec.latent_size:
        raise UnibtfError(f"latent maps must be (H, W, {codec.latent_size}) for this model, "
                          f"got {lat.shape}")
    hits = intersect_scene(scene)
    light, view, scale, lit = shade_directions(scene, hits)
    u = hits.uv[lit, 0] * scene.tiling[0]
    v = hits.uv[lit, 1] * scene.tiling[1]
    if mip:
        levels = pyramid if pyramid is not None else build_pyramid(lat, filter=mip_filter)
        foot = _texel_footprint(hits, scene.tiling, lat.shape[0], lat.shape[1])[lit]
        z = lookup_trilinear(levels, u, v, mip_level(foot, len(levels)))  # (N', k)
    else:
        z = lookup_bilinear(lat, u, v)  # (N', k)
    values = np.zeros((hits.position.shape[0], 3), dtype=np.float32)
    if z.shape[0]:
        rgb = np.empty((z.shape[0], 3), dtype=np.float32)
        lf, vf = light[lit].astype(np.float32), view[lit].astype(np.float32)
        for s in range(0, z.shape[0], batch):
            rgb[s:s + batch] = codec.decode(np.ascontiguousarray(z[s:s + batch]),
                                            lf[s:s + batch], vf[s:s + batch])
        values[lit] = rgb * scale[lit, None].astype(np.float32)
    return _image(scene, hits, values)


def _shepard(best: torch.Tensor) -> torch.Tensor:
    """Scores (c, q) (light . l + view . v) -> normalised inverse-distance weights."""
    w = 1.0 / (torch.clamp(2.0 - best, min=0.0) + 1e-3) ** 2
    return w / w.sum(dim=1, keepdim=True)


def _top_pairs(sampling, light: np.ndarray, view: np.ndarray, neighbours: int,
               chunk: int = 4096):
    """Nearest measured pairs and Shepard weights: (N, q) int64 indices, (N, q) float32.

    A product sampling (pair = v * n_lights + l) is searched per factor: the q best sums
    a_l + b_v lie among the q best lights x the q best views, so the search costs
    O(n_lights + n_views) per pixel instead of O(n).
    """
    q = min(int(neighbours), len(sampling))
    idx = np.empty((light.shape[0], q), dtype=np.int64)
    wts = np.empty((light.shape[0], q), dtype=np.float32)
    product = getattr(sampling, "n_lights", None) is not None
    if product:
        ld = torch.tensor(np.asarray(sampling.light_directions()), dtype=torch.float32)
        vd = torch.tensor(np.asarray(sampling.view_directions()), dtype=torch.float32)
        ql, qv = min(q, ld.shape[0]), min(q, vd.shape[0])
    else:
        sl = torch.tensor(np.asarray(sampling.light), dtype=torch.float32)  # [n, 3]
        sv = torch.tensor(np.asarray(sampling.view), dtype=torch.float32)
    for s in range(0, light.shape[0], chunk):
        lt = torch.as_tensor(light[s:s + chunk], dtype=torch.float32)  # [c, 3]
        vw = torch.as_tensor(view[s:s + chunk], dtype=torch.float32)
        if product:
            bl, al = torch.topk(lt @ ld.T, ql, dim=1)  # [c, ql]
            bv, av = torch.topk(vw @ vd.T, qv, dim=1)  # [c, qv]
            sums = (bl[:, :, None] + bv[:, None, :]).reshape(lt.shape[0], -1)  # [c, ql*qv]
            cand = (av[:, None, :] * ld.shape[0] + al[:, :, None]).reshape(lt.shape[0], -1)
            best, pos = torch.topk(sums, q, dim=1)
            arg = torch.gather(cand, 1, pos)
        else:
            best, arg = torch.topk(lt @ sl.T + vw @ sv.T, q, dim=1)  # [c, n] -> [c, q]
        idx[s:s + chunk] = arg.numpy()
        wts[s:s + chunk] = _shepard(best).numpy()
    return idx, wts


def _top_pairs_reference(sampling, light: np.ndarray, view: np.ndarray, neighbours: int):
    """Brute force over all pairs, for tests: (N, q) indices, (N, q) weights."""
    score = torch.as_tensor(light @ sampling.light.T + view @ sampling.view.T,
                            dtype=torch.float32)
    best, arg = torch.topk(score, min(int(neighbours), len(sampling)), dim=1)
    return arg.numpy(), _shepard(best).numpy()


def render_btf_reference(btf, scene: SceneSpec, neighbours: int = REFERENCE_NEIGHBOURS,
                         max_bytes: int = 1 << 30) -> np.ndarray:
    """Render ``scene`` from the measured BTF ``btf`` itself -> (H, W, 3) linear.

    See the module docstring for the interpolation. A BTF of at most ``max_bytes``
    is loaded whole; a larger one is read one measured image per pair in use.
    """
    hits = intersect_scene(scene)
    light, view, scale, lit = shade_directions(scene, hits)
    h, w = btf.height, btf.width
    x = hits.uv[lit, 0] * scene.tiling[0] * w - 0.5  # continuous column (texture.py)
    y = (1.0 - hits.uv[lit, 1] * scene.tiling[1]) * h - 0.5  # continuous row
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    corners = [((y0 + dy) % h, (x0 + dx) % w, wy * wx)
               for dy, wy in ((0, 1 - fy), (1, fy)) for dx, wx in ((0, 1 - fx), (1, fx))]
    pairs, pair_w = _top_pairs(btf.sampling, light[lit], view[lit], neighbours)  # (N', q)
    rgb = np.zeros((pairs.shape[0], 3), dtype=np.float32)
    if btf.nbytes <= max_bytes:
        data = np.asarray(btf.to_array(max_bytes=max_bytes), dtype=np.float32)  # (H, W, n, 3)
        for ys, xs, wb in corners:
            vals = data[ys[:, None], xs[:, None], pairs]  # (N', q, 3)
            rgb += wb[:, None] * np.einsum("nq,nqc->nc", pair_w, vals)
    else:
        for p in np.unique(pairs):
            sel_n, sel_q = np.nonzero(pairs == p)
            img = np.asarray(btf.image(int(p)), dtype=np.float32)  # (H, W, 3)
            for ys, xs, wb in corners:
                contrib = (wb[sel_n] * pair_w[sel_n, sel_q])[:, None] * img[ys[sel_n], xs[sel_n]]
                np.add.at(rgb, sel_n, contrib)
    values = np.zeros((hits.position.shape[0], 3), dtype=np.float32)
    values[lit] = rgb * scale[lit, None].astype(np.float32)
    return _image(scene, hits, values)
