"""Rendering a MicroSurface to a BTF: every (light, view) pair of any Sampling.

Values are **linear radiance for unit irradiance**: a collimated light of unit
irradiance (measured perpendicular to the beam) shines from the light direction, and a
texel holds the radiance leaving the height field towards the view, i.e.
``f_r(l, v) * max(0, n . l) * shadow`` summed over the lobes plus a one-bounce term,
where ``n`` is the local height-field normal at the point that the view ray hits. A flat
white Lambertian plane would read ``cos(theta_light) / pi``. Values are non-negative,
finite and HDR (coat highlights reach tens).

How it is fast (all tensor code, no loop over texels):

- per view direction: march the view ray from the reference plane (height 0, the mean
  of the height field) down into the height field, refine the hit by bisection, and
  gather the shading attributes at the hit (parallax and masking);
- per light direction: a soft shadow map on the height-field grid (march towards the
  light), the irradiance ``cos * shadow``, its subsurface blur (FFT) and a one-bounce
  interreflection term ``(1 - V) * blur(albedo * irradiance)`` with V the
  cosine-weighted sky visibility;
- per (light, view) pair: a gather of the light's maps at the view's hit pixels plus a
  lobe evaluation, batched over (lights of one view, pixels);
- rendering happens at ``supersample`` times the texel resolution and is box-filtered
  down (antialiasing), then mild multiplicative sensor noise is added.

Exact zeros: a point that is fully shadowed (shadow map 0) gets no direct light and no
lobe; with no subsurface blur and a zero ``bounce_map`` there it has no indirect light
either, so it renders 0.0 exactly, and the sensor noise, being multiplicative, keeps it
0.0 (deep pile, velvet). Optional lobes (``spec_slope`` flakes, ``translucency``) are
evaluated only when the surface sets them, so a surface that does not renders the same
bytes as before they existed.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..sampling import Sampling
from .heightfield import gaussian_blur, height_normals, sample_wrapped
from .surface import MicroSurface

__all__ = ["render_surface", "march_views", "shadow_maps", "sky_visibility"]

_MIN_COS = 0.05  # directions flatter than this are treated as this grazing
_PAIR_BLOCK = 1 << 20  # pixels x lights evaluated at once


def _as_tensor(a, dtype=torch.float32) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(dtype)


def march_views(height: torch.Tensor, views: np.ndarray, step_px: float = 0.5,
                refine: int = 7) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each pixel's view ray hits the height field.

    ``height`` is ``(R, R)`` (tile units, reference plane at 0), ``views`` ``(V, 3)``
    unit vectors pointing from the surface towards the eye. The ray through pixel
    centre (row, col) on the reference plane is followed from above the highest point
    down to below the lowest; the first crossing is refined by bisection. Returns
    float pixel coordinates ``(cols, rows)``, each ``(V, R * R)``.
    """
    r = height.shape[0]
    hmax = float(height.max()) + 1e-4
    hmin = float(height.min()) - 1e-4
    v = torch.as_tensor(views, dtype=torch.float32)
    vz = v[:, 2].clamp_min(_MIN_COS)
    dcol = (v[:, 0] * r)[:, None]  # pixels per unit of ray parameter t
    drow = (-v[:, 1] * r)[:, None]
    t_top = (hmax / vz)[:, None]  # (V, 1)
    t_bot = (hmin / vz)[:, None]
    travel = float(((t_top - t_bot)[:, 0] * torch.hypot(dcol[:, 0], drow[:, 0])).max())
    steps = max(2, int(math.ceil(travel / step_px)))
    dt = (t_top - t_bot) / steps
    idx = torch.arange(r * r)
    col0 = (idx % r).to(torch.float32)[None, :]  # (1, P)
    row0 = (idx // r).to(torch.float32)[None, :]
    shape = (len(v), r * r)
    above = t_top.expand(shape).clone()  # last parameter known above the surface
    below = t_bot.expand(shape).clone()  # first parameter known below
    found = torch.zeros(shape, dtype=torch.bool)
    vz2 = vz[:, None]
    for k in range(1, steps + 1):
        t = t_top - k * dt
        h = sample_wrapped(height, col0 + t * dcol, row0 + t * drow)
        hit = (t * vz2 <= h) & ~found
        below = torch.where(hit, t.expand(shape), below)
        above = torch.where(hit, (t + dt).expand(shape), above)
        found |= hit
    for _ in range(refine):
        mid = 0.5 * (above + below)
        h = sample_wrapped(height, col0 + mid * dcol, row0 + mid * drow)
        is_below = mid * vz2 <= h
        below = torch.where(is_below, mid, below)
        above = torch.where(is_below, above, mid)
    t = 0.5 * (above + below)
    return col0 + t * dcol, row0 + t * drow


def shadow_maps(height: torch.Tensor, lights: np.ndarray, step_px: float = 0.75,
                light_radius_deg: float = 2.0) -> torch.Tensor:
    """Soft self-shadowing ``(L, R * R)`` in [0, 1] of every grid point for each light.

    From each surface point the ray towards the light is marched until it clears the
    highest point. The steepest occluder, as the tangent of its elevation above the
    ray seen from the point, against a light source of angular radius
    ``light_radius_deg``, gives the visible fraction of the source (a penumbra that
    widens with the occluder's distance, as a real one does).
    """
    r = height.shape[0]
    lights = torch.as_tensor(lights, dtype=torch.float32)
    hflat = height.reshape(1, -1)
    span = float(height.max() - height.min())
    lxy = torch.hypot(lights[:, 0], lights[:, 1])
    lz = lights[:, 2].clamp_min(_MIN_COS)
    travel = span * r * lxy / lz  # pixels to clear the field
    out = torch.ones(len(lights), r * r)
    active = travel > 1e-3
    if not bool(active.any()) or span <= 0:
        return out
    la = lights[active]
    lxy_a, lz_a, travel_a = lxy[active], lz[active], travel[active]
    steps = max(1, int(math.ceil(float(travel_a.max()) / step_px)))
    ds = (travel_a / steps)[:, None]  # (La, 1) pixels per step
    ucol = (la[:, 0] / lxy_a)[:, None]
    urow = (-la[:, 1] / lxy_a)[:, None]
    rise = (lz_a / lxy_a / r)[:, None]  # tile units of height per pixel
    idx = torch.arange(r * r)
    col0 = (idx % r).to(torch.float32)[None, :]
    row0 = (idx // r).to(torch.float32)[None, :]
    bias = 0.05 / r
    occl = torch.full((len(la), r * r), -1e3)  # steepest tan(elevation above the ray)
    for k in range(1, steps + 1):
        s = k * ds
        h = sample_wrapped(height, col0 + s * ucol, row0 + s * urow)
        occl = torch.maximum(occl, (h - (hflat + s * rise + bias)) / (s / r))
    tan_radius = math.tan(math.radians(light_radius_deg))
    out[active] = (0.5 - occl / (2.0 * tan_radius)).clamp(0.0, 1.0)
    return out


def sky_visibility(height: np.ndarray, azimuths: int = 8, max_radius_px: int = 24) -> np.ndarray:
    """Cosine-weighted fraction ``(R, R)`` of the sky that each grid point sees.

    For each of ``azimuths`` directions the horizon elevation beta is the steepest rise
    of the height field within ``max_radius_px``; an azimuth slice then contributes
    ``cos(beta)^2`` (the cosine-weighted visible part of its quarter circle).
    """
    r = height.shape[0]
    h = torch.as_tensor(height, dtype=torch.float32)
    idx = torch.arange(r * r)
    col0 = (idx % r).to(torch.float32)
    row0 = (idx // r).to(torch.float32)
    hflat = h.reshape(-1)
    radius = min(max_radius_px, max(2, r // 3))
    vis = torch.zeros(r * r)
    for a in range(azimuths):
        phi = 2 * math.pi * a / azimuths
        dc, dr = math.cos(phi), -math.sin(phi)
        best = torch.zeros(r * r)
        for s in range(1, radius + 1):
            hs = sample_wrapped(h, col0 + s * dc, row0 + s * dr)
            best = torch.maximum(best, (hs - hflat) / (s / r))
        vis += 1.0 / (1.0 + best * best)  # cos^2(atan(best))
    return (vis / azimuths).reshape(r, r).numpy()


def _unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    uniq, inverse = np.unique(np.asarray(a), axis=0, return_inverse=True)
    return uniq, inverse.reshape(-1)


def _dot(d: torch.Tensor, n: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Directions ``(L, 3)`` . per-pixel vectors given as contiguous components
    ``(nx, ny, nz)``, each ``(1, P)`` -> ``(L, P)`` (plain elementwise, fixed order)."""
    return d[:, 0:1] * n[0] + d[:, 1:2] * n[1] + d[:, 2:3] * n[2]


def _components(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(P, 3)`` -> three contiguous ``(1, P)`` rows (fast broadcasting in `_dot`)."""
    return tuple(n[None, :, i].contiguous() for i in range(3))


def _ggx(ndh: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    a2 = alpha * alpha
    den = ndh * ndh * (a2 - 1.0) + 1.0
    return a2 / (math.pi * den * den)


def _smith(ndl: torch.Tensor, ndv: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    k = 0.5 * alpha
    return ndl / (ndl * (1.0 - k) + k) * (ndv / (ndv * (1.0 - k) + k))


def render_surface(surface: MicroSurface, sampling: Sampling, supersample: int = 1,
                   noise_level: float = 0.01, noise_seed: int = 0,
                   progress: bool = False, threads: int | None = 1,
                   shadows: bool = True) -> np.ndarray:
    """Render ``surface`` at every pair of ``sampling``.

    Returns ``(T, T, n, 3)`` float32 with ``T = R / supersample``, texel rows top-down.
    ``threads`` is the torch thread count while rendering (None: leave it). One is the
    default because on a shared, loaded CPU torch's intra-op threads slow elementwise
    work down by 10-50x (measured); parallelism comes from `build_database` workers.
    The values do not depend on it (all hot-path ops are elementwise or gathers).
    ``shadows=False`` turns self-shadowing off (for ablations and tests).
    """
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        return _render_surface(surface, sampling, supersample, noise_level, noise_seed, progress,
                               shadows)
    finally:
        torch.set_num_threads(previous)


# per-light and per-view passes with their closures; the output is pinned bit for bit
# (tests/synth/test_bonn_pins.py), so it is not split this round
def _render_surface(surface: MicroSurface, sampling: Sampling, supersample: int,  # noqa: C901
                    noise_level: float, noise_seed: int, progress: bool,
                    shadows: bool = True) -> np.ndarray:
    r = surface.resolution
    ss = int(supersample)
    if r % ss:
        raise ValueError(f"grid resolution {r} is not a multiple of supersample {ss}")
    t_res = r // ss
    p = r * r
    n = len(sampling)
    height = _as_tensor(surface.height)
    normals = _as_tensor(height_normals(surface.height)).reshape(p, 3)
    albedo = _as_tensor(surface.albedo).reshape(p, 3)

    # ---- per light: shadows, irradiance, subsurface, one bounce -------------------
    lights_u, light_of_pair = _unique_rows(sampling.light)  # (Lu, 3), (n,)
    views_u, view_of_pair = _unique_rows(sampling.view)
    shadow = (shadow_maps(height, lights_u) if shadows
              else torch.ones(len(lights_u), p))  # (Lu, P)
    lights_t = torch.as_tensor(lights_u, dtype=torch.float32)
    cos_l = _dot(lights_t, _components(normals)).clamp_min(0.0)  # (Lu, P)
    irr = (cos_l * shadow).reshape(-1, r, r).numpy().astype(np.float64)  # (Lu, R, R)
    if surface.sss_weight > 0 and surface.sss_radius_px > 0:
        irr = ((1.0 - surface.sss_weight) * irr
               + surface.sss_weight * gaussian_blur(irr, surface.sss_radius_px))
    vis = sky_visibility(surface.height)  # (R, R)
    diffuse_irr = np.repeat(irr[..., None], 3, axis=-1)  # (Lu, R, R, 3)
    if surface.bounce > 0:
        lit = irr[..., None] * surface.albedo[None]  # (Lu, R, R, 3) radiosity / pi * pi
        neigh = gaussian_blur(np.moveaxis(lit, -1, 1), max(1.0, r / 24.0))  # (Lu, 3, R, R)
        reach = (1.0 - vis) if surface.bounce_map is None else (1.0 - vis) * surface.bounce_map
        diffuse_irr += surface.bounce * reach[None, ..., None] * np.moveaxis(neigh, 1, -1)
    diffuse_irr = _as_tensor(diffuse_irr).reshape(len(lights_u), p, 3)  # (Lu, P, 3)

    # ---- per view: hit points and attributes there ----------------------------------
    cols, rows = march_views(height, views_u)  # (Vu, P) each
    near = (torch.remainder(torch.round(rows).long(), r) * r
            + torch.remainder(torch.round(cols).long(), r))  # (Vu, P) flat grid index

    def grid(a):
        return None if a is None else _as_tensor(a)

    spec_color = grid(surface.spec_color)
    alpha_t, alpha_b = grid(surface.alpha_t), grid(surface.alpha_b)
    tangent = grid(surface.tangent_angle)
    coat_w = grid(surface.coat_weight)
    sheen_c = grid(surface.sheen_color)
    coat_normals = None
    if coat_w is not None:
        smooth = gaussian_blur(surface.height.astype(np.float64), surface.coat_smoothing_px)
        coat_normals = _as_tensor(height_normals(smooth))
    normal_grid = normals.reshape(r, r, 3)
    spec_normal_grid = None
    if surface.spec_slope is not None:  # the flakes' normals: extra gradient, spec lobe only
        nz = normal_grid[..., 2:3]
        slope = _as_tensor(surface.spec_slope)
        spec_normal_grid = torch.cat([normal_grid[..., :2] / nz - slope, torch.ones_like(nz)], -1)
        spec_normal_grid = spec_normal_grid / spec_normal_grid.norm(dim=-1, keepdim=True)
    trans = grid(surface.translucency)
    light_z = lights_t[:, 2].clamp_min(0.0)  # (Lu,) plane irradiance of each light
    albedo_grid = albedo.reshape(r, r, 3)

    out = np.empty((t_res * t_res, n, 3), np.float32)
    groups = [np.flatnonzero(view_of_pair == g) for g in range(len(views_u))]
    it = range(len(views_u))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="render views", unit="view", leave=False)
    for g in it:
        pairs = groups[g]
        if pairs.size == 0:
            continue
        c, rw = cols[g], rows[g]
        nh = sample_wrapped(normal_grid, c, rw)
        nh = nh / nh.norm(dim=-1, keepdim=True)  # (P, 3)
        alb = sample_wrapped(albedo_grid, c, rw)  # (P, 3)
        f0 = sample_wrapped(spec_color, c, rw)
        at = sample_wrapped(alpha_t, c, rw)
        ab = sample_wrapped(alpha_b, c, rw)
        v = torch.as_tensor(views_u[g], dtype=torch.float32)
        ndv = (nh[:, 0] * v[0] + nh[:, 1] * v[1] + nh[:, 2] * v[2]).clamp_min(1e-3)  # (P,)
        ns, ndv_s = nh, ndv  # the specular lobe's normal (flakes tilt it)
        if spec_normal_grid is not None:
            ns = sample_wrapped(spec_normal_grid, c, rw)
            ns = ns / ns.norm(dim=-1, keepdim=True)
            ndv_s = (ns[:, 0] * v[0] + ns[:, 1] * v[1] + ns[:, 2] * v[2]).clamp_min(1e-3)
        tdir = bdir = None
        if tangent is not None:
            ang = sample_wrapped(tangent, c, rw)
            tdir = torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)], -1)
            tdir = tdir - (tdir * ns).sum(-1, keepdim=True) * ns
            tdir = tdir / tdir.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            bdir = torch.linalg.cross(ns, tdir)
        if coat_w is not None:
            cw = sample_wrapped(coat_w, c, rw)
            nc = sample_wrapped(coat_normals, c, rw)
            nc = nc / nc.norm(dim=-1, keepdim=True)
            ndv_c = (nc[:, 0] * v[0] + nc[:, 1] * v[1] + nc[:, 2] * v[2]).clamp_min(1e-3)
        if sheen_c is not None:
            shc = sample_wrapped(sheen_c, c, rw)
        if trans is not None:
            tr = sample_wrapped(trans, c, rw) / math.pi  # (P, 3)
        idx = near[g]  # (P,)
        nh_c = _components(nh)
        ns_c = nh_c if ns is nh else _components(ns)
        tdir_c = bdir_c = nc_c = None
        if tdir is not None:
            tdir_c, bdir_c = _components(tdir), _components(bdir)
        if coat_w is not None:
            nc_c = _components(nc)
        light_ids = light_of_pair[pairs]
        all_lights = np.array_equal(light_ids, np.arange(len(lights_u)))
        rng = np.random.default_rng([noise_seed, g])
        noise = rng.standard_normal((len(pairs), t_res * t_res, 3), dtype=np.float32)
        block = max(1, _PAIR_BLOCK // p)
        for s0 in range(0, len(pairs), block):
            lid = torch.as_tensor(light_ids[s0:s0 + block])
            l = lights_t[lid]  # (L, 3)
            hv = l + v
            hv = hv / hv.norm(dim=-1, keepdim=True)
            w5 = (1.0 - (l * hv).sum(-1).clamp(0.0, 1.0)) ** 5  # (L,) Schlick weight
            ndl = _dot(l, nh_c).clamp_min(0.0)  # (L, P)
            ndh = _dot(hv, nh_c)
            ndl_s, ndh_s = ndl, ndh
            if ns is not nh:
                ndl_s = _dot(l, ns_c).clamp_min(0.0)
                ndh_s = _dot(hv, ns_c)
            whole = all_lights and len(lid) == len(lights_u)
            sh = (shadow if whole else shadow[lid]).index_select(1, idx)  # (L, P)
            if tdir is not None:
                th = _dot(hv, tdir_c)
                bh = _dot(hv, bdir_c)
                den = th * th / (at * at) + bh * bh / (ab * ab) + ndh_s * ndh_s
                d = 1.0 / (math.pi * at * ab * den * den)
                alpha = torch.sqrt(at * ab)
            else:
                d = _ggx(ndh_s, at)
                alpha = at
            spec = (d * _smith(ndl_s, ndv_s, alpha) / (4.0 * ndv_s)) * (ndh_s > 0)  # (L, P)
            fres = f0[None] + (1.0 - f0[None]) * w5[:, None, None]  # (L, P, 3)
            value = spec[..., None] * fres
            base_att = None
            if coat_w is not None:
                ndl_c = _dot(l, nc_c).clamp_min(0.0)
                ndh_c = _dot(hv, nc_c)
                a_c = torch.tensor(surface.coat_alpha)
                coat = _ggx(ndh_c, a_c) * _smith(ndl_c, ndv_c, a_c) / (4.0 * ndv_c)
                f_coat = 0.04 + 0.96 * w5[:, None]  # (L, 1)
                coat = coat * (ndh_c > 0) * cw * f_coat  # (L, P)
                base_att = 1.0 - cw * f_coat
                value = value * base_att[..., None] + coat[..., None]
            if sheen_c is not None:
                inv_r = 1.0 / surface.sheen_rough
                sin2 = (1.0 - ndh * ndh).clamp_min(0.0)
                d_s = (2.0 + inv_r) / (2.0 * math.pi) * sin2 ** (0.5 * inv_r)
                vis_s = 1.0 / (4.0 * (ndl + ndv - ndl * ndv)).clamp_min(1e-3)
                value = value + (d_s * vis_s * ndl)[..., None] * shc[None]
            value *= sh[..., None]
            diff = (diffuse_irr if whole else diffuse_irr[lid]).index_select(1, idx)
            diff *= (alb / math.pi)[None]  # (L, P, 3)
            if trans is not None:  # light through the sheet: shadowed points glow too
                diff += light_z[lid][:, None, None] * tr[None]
            if base_att is not None:
                diff *= base_att[..., None]
            value += diff  # (L, P, 3) on the fine grid
            value = _box_filter(value.reshape(-1, r, r, 3), ss)  # (L, T, T, 3)
            value = value.reshape(len(lid), t_res * t_res, 3).numpy()
            value = value * (1.0 + noise_level * noise[s0:s0 + block])
            np.maximum(value, 0.0, out=value)
            sel = pairs[s0:s0 + block]
            if sel[-1] - sel[0] == len(sel) - 1:
                out[:, sel[0]:sel[-1] + 1] = value.transpose(1, 0, 2)
            else:
                out[:, sel] = value.transpose(1, 0, 2)
    return out.reshape(t_res, t_res, n, 3)


def _box_filter(x: torch.Tensor, ss: int) -> torch.Tensor:
    """``(L, R, R, C)`` -> ``(L, R/ss, R/ss, C)`` mean over ss x ss blocks (fixed order)."""
    if ss == 1:
        return x
    l, r, _, c = x.shape
    t = r // ss
    x = x.reshape(l, t, ss, t, ss, c)
    acc = x[:, :, 0, :, 0]
    for a in range(ss):
        for b in range(ss):
            if a or b:
                acc = acc + x[:, :, a, :, b]
    return acc / (ss * ss)
