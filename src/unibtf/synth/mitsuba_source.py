"""A second, independent BTF source: Mitsuba 3 path tracing of a MicroSurface.

Owns `render_surface_mitsuba`, which turns a `MicroSurface` into a BTF by real light
transport instead of our own tensor renderer (`unibtf.synth.render`), in the same value
convention (linear radiance for unit irradiance: a flat white Lambertian plane reads
``cos(theta_light) / pi``) and the same texel layout (``(T, T, n, 3)``, row 0 = top =
largest v, u along the columns). It also owns `MITSUBA_CLASSES` (the classes this
source can make) and `MAPPING` (what of a MicroSurface is modelled, and how).

Scene. The height field becomes a triangle mesh with one vertex per grid pixel centre
(world x = u, y = v, z = height, tile units), smooth vertex normals from
`heightfield.height_normals`, texture coordinates following the grid, tiled
periodically: ``K`` copies of the tile on every side of the centre tile, ``K`` chosen
so that a ray at the sampling's flattest direction (at most 85 deg from the normal)
that enters over the centre tile, and its shadow ray, stay on the mesh. One
``directional`` emitter of unit irradiance; Mitsuba's ``path`` integrator
(``max_depth`` 2 = direct light only, 3 = one bounce, ...), so shadows, masking and
interreflection come from ray tracing, and so does the Monte Carlo noise.

Sensor. No film: for every texel, ``spp`` rays start above the highest point of the
height field, aimed along ``-view`` so that each passes through a uniformly random point
of the texel's footprint on the reference plane (height 0), and go to the integrator's
``sample``; their mean is the texel's value. One integrator call renders every view of
one light direction at once (at most `MAX_LANES` rays, else a few calls); the light
changes through ``mi.traverse`` + ``update()`` on one loaded scene, and everything that
varies per call is an opaque (evaluated) array, so Dr.Jit compiles the path kernel once
per lobe structure and process (its on-disk cache serves later processes). Sparse
samplings (one light per pair) are grouped by light the same way.

Reflectance. Per-pixel maps become ``bitmap`` textures (bilinear, repeat) on a sum of
lobes, built as nested ``blendbsdf`` with equal weights over reflectances scaled by the
lobe count (a blend of K lobes at weights 1/K, each scaled by K, is their sum); see
`MAPPING` for each field.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import UnibtfError
from ..sampling import Sampling
from .classes import ALL_CLASSES
from .heightfield import height_normals
from .surface import MicroSurface

__all__ = ["render_surface_mitsuba", "MITSUBA_CLASSES", "MAPPING", "MAX_LANES",
           "tile_copies", "surface_mesh_arrays"]

MITSUBA_CLASSES: tuple[str, ...] = tuple(ALL_CLASSES)
"""The material classes this source makes (their MicroSurface fields are all mapped
or stated as not modelled in `MAPPING`)."""

MAPPING: dict[str, str] = {
    "height": "triangle mesh, one vertex per grid pixel centre, smooth vertex normals "
              "(central differences, as our renderer), tiled periodically",
    "albedo": "diffuse lobe reflectance (bitmap)",
    "spec_color": "GGX conductor lobe whose Fresnel has F0 = spec_color at normal "
                  "incidence (eta = (1 + sqrt F0) / (1 - sqrt F0), k = 0: the dielectric "
                  "Fresnel curve of that F0, not Schlick's); omitted where all zero",
    "alpha_t/alpha_b": "that lobe's GGX alpha along u and v (bitmaps)",
    "tangent_angle": "approximated: alpha_u = sqrt(at^2 cos^2 + ab^2 sin^2), alpha_v = "
                     "sqrt(at^2 sin^2 + ab^2 cos^2); the lobe's axes stay on u and v",
    "coat_weight/coat_alpha": "a second GGX lobe (F0 0.04, isotropic alpha coat_alpha, "
                              "scaled by coat_weight); the layers below are dimmed by "
                              "(1 - 0.04 coat_weight) at every angle (our renderer: "
                              "1 - coat_weight F(angle))",
    "coat_smoothing_px": "not modelled: the coat follows the mesh normal",
    "sheen_color/sheen_rough": "the same Charlie-style sheen lobe as our renderer "
                               "(plugin unibtf_sheen, cosine-sampled), on the mesh normal",
    "sss_weight/sss_radius_px": "not modelled (no subsurface transport)",
    "bounce/bounce_map": "not used: interreflection is traced (max_depth); exact zeros "
                         "come where no path reaches the light",
    "spec_slope": "a normal map (Mitsuba normalmap) on the specular lobe only: the tilted "
                  "normal expressed in the mesh's shading frame",
    "translucency": "approximated: added to the diffuse reflectance, so the glow is "
                    "shadowed by the geometry (ours: shadowed or not; no light comes "
                    "through the sheet in this one-sided scene)",
    "metallic": "a hint only: the specular lobe is the same conductor lobe either way",
}
"""What each MicroSurface field becomes in the Mitsuba scene."""

MAX_LANES = 1 << 21
"""Rays per integrator call (the wavefront); larger renders take several calls."""
MAX_THETA_DEG = 85.0
"""Tiling is sized for directions up to this far from the normal."""
MAX_COPIES = 6
_BLACK = 1e-6


def _mitsuba():
    from ..mitsuba_runtime import available

    ok, why = available()
    if not ok:
        raise UnibtfError(why)
    import mitsuba as mi

    if mi.variant() != "llvm_ad_rgb":
        mi.set_variant("llvm_ad_rgb")
    _register_sheen(mi)
    return mi


_SHEEN_REGISTERED: list[str] = []


def _register_sheen(mi) -> None:
    """Register the ``unibtf_sheen`` BSDF (once per variant)."""
    if mi.variant() in _SHEEN_REGISTERED:
        return
    import drjit as dr

    class SheenBSDF(mi.BSDF):
        """``unibtf_sheen``: the grazing sheen lobe of `unibtf.synth.render`, f =
        color (2 + 1/r) / (2 pi) sin^2(theta_h)^(1/(2r)) / (4 (cos_l + cos_v - cos_l
        cos_v)). Parameters: ``color`` (texture or float), ``rough`` (r, float).
        Cosine-weighted sampling; glossy reflection, front side only."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            c = props.get("color", 1.0)
            self.texture = c if isinstance(c, mi.Texture) else None
            self.const = None if self.texture is not None else mi.Color3f(c)
            self.inv_r = 1.0 / float(props.get("rough", 0.4))
            flags = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
            self.m_components = [flags]
            self.m_flags = flags

        def _value(self, si, wo, active):  # f * cos(light)
            ndv, ndl = mi.Frame3f.cos_theta(si.wi), mi.Frame3f.cos_theta(wo)
            h = dr.normalize(si.wi + wo)
            sin2 = dr.maximum(1.0 - h.z * h.z, 0.0)
            d = (2.0 + self.inv_r) / (2.0 * dr.pi) * dr.power(sin2, 0.5 * self.inv_r)
            vis = 1.0 / dr.maximum(4.0 * (ndl + ndv - ndl * ndv), 1e-3)
            ok = active & (ndv > 0) & (ndl > 0)
            color = self.texture.eval(si, active) if self.texture is not None else self.const
            return dr.select(ok, color * (d * vis * ndl), 0.0), ok

        def sample(self, ctx, si, sample1, sample2, active=True):
            bs = mi.BSDFSample3f()
            bs.wo = mi.warp.square_to_cosine_hemisphere(sample2)
            bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(bs.wo)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = mi.UInt32(0)
            value, ok = self._value(si, bs.wo, active)
            return bs, dr.select(ok & (bs.pdf > 0), value / bs.pdf, 0.0)

        def eval(self, ctx, si, wo, active=True):
            return self._value(si, wo, active)[0]

        def pdf(self, ctx, si, wo, active=True):
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0)
            return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def to_string(self):
            return f"unibtf_sheen[rough={1.0 / self.inv_r:g}]"

    mi.register_bsdf("unibtf_sheen", lambda props: SheenBSDF(props))
    _SHEEN_REGISTERED.append(mi.variant())


def tile_copies(height: np.ndarray, max_theta_deg: float) -> int:
    """Copies of the tile on each side of the centre tile that keep a ray at
    ``max_theta_deg`` (capped at `MAX_THETA_DEG`) entering over the centre tile, and its
    shadow ray, on the mesh: twice the height span times tan(theta), at least 1."""
    span = float(np.max(height) - np.min(height))
    theta = math.radians(min(float(max_theta_deg), MAX_THETA_DEG))
    return int(min(MAX_COPIES, max(1, math.ceil(2.0 * span * math.tan(theta) + 1e-9))))


def surface_mesh_arrays(height: np.ndarray, copies: int):
    """The periodically tiled height-field mesh: ``(positions (V, 3), normals (V, 3),
    uvs (V, 2), faces (F, 3))`` with ``(2 copies + 1) R + 1`` vertices per side.

    Vertex (i, j) sits at the centre of grid pixel (row j mod R, col i mod R) of the
    extended grid: x = (i + 0.5) / R, y = 1 - (j + 0.5) / R (row 0 = top = largest v),
    z = height. Texture coordinates are (x, 1 - y), so that a bitmap's row index is the
    grid row (Mitsuba's bitmaps put row 0 at texture v = 0)."""
    r = height.shape[0]
    m = (2 * copies + 1) * r + 1
    ext = np.arange(m) - copies * r  # extended pixel index
    wrap = np.mod(ext, r)
    cols, rows = np.meshgrid(ext, ext)  # [j, i]
    x = (cols + 0.5) / r
    y = 1.0 - (rows + 0.5) / r
    z = height[np.ix_(wrap, wrap)]
    nrm = height_normals(np.asarray(height, np.float64))[np.ix_(wrap, wrap)]
    pos = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    uv = np.stack([x, 1.0 - y], axis=-1).reshape(-1, 2)
    j, i = np.meshgrid(np.arange(m - 1), np.arange(m - 1), indexing="ij")
    a = (j * m + i).ravel()
    b, c, d = a + 1, a + m + 1, a + m  # right, lower right, below (rows run down)
    # counter-clockwise seen from above (+z): a (top left), d (below), c, then a, c, b
    faces = np.concatenate([np.stack([a, d, c], 1), np.stack([a, c, b], 1)])
    return pos, nrm.reshape(-1, 3), uv, faces


def _bitmap(mi, values: np.ndarray) -> dict:
    a = np.ascontiguousarray(values, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    return {"type": "bitmap", "bitmap": mi.Bitmap(a), "raw": True, "filter_type": "bilinear",
            "wrap_mode": "repeat"}


def _texture(mi, values: np.ndarray):
    """A bitmap, or a plain float where the map is constant (no lookups)."""
    a = np.asarray(values, np.float64)
    return float(a.flat[0]) if a.size and np.all(a == a.flat[0]) else _bitmap(mi, a)


def _lobes(mi, s: MicroSurface) -> list[dict]:
    """The additive lobes of ``s`` as Mitsuba BSDF dicts, each before scaling (see
    `MAPPING`); the caller scales each lobe's reflectance by the lobe count."""
    base = 1.0
    lobes = []
    coat = None
    if s.coat_weight is not None and float(np.max(s.coat_weight)) > _BLACK:
        base = 1.0 - 0.04 * np.asarray(s.coat_weight, np.float64)[..., None]
        coat = {"type": "roughconductor", "distribution": "ggx",
                "alpha": float(s.coat_alpha), "eta": 1.5, "k": 0.0,
                "specular_reflectance": np.repeat(np.asarray(s.coat_weight)[..., None], 3, -1)}
    diffuse = np.asarray(s.albedo, np.float64)
    if s.translucency is not None:
        diffuse = diffuse + np.asarray(s.translucency, np.float64)
    lobes.append({"type": "diffuse", "reflectance": diffuse * base})
    f0 = np.clip(np.asarray(s.spec_color, np.float64), 0.0, 0.999)
    if float(f0.max()) > _BLACK:
        sq = np.sqrt(f0)
        at = np.asarray(s.alpha_t, np.float64)
        ab = np.asarray(s.alpha_b, np.float64)
        if s.tangent_angle is not None:
            c2 = np.cos(s.tangent_angle) ** 2
            au = np.sqrt(at * at * c2 + ab * ab * (1 - c2))
            av = np.sqrt(at * at * (1 - c2) + ab * ab * c2)
        else:
            au, av = at, ab
        spec = {"type": "roughconductor", "distribution": "ggx",
                "alpha_u": au, "alpha_v": av, "eta": (1 + sq) / (1 - sq), "k": 0.0,
                "specular_reflectance": np.broadcast_to(base, f0.shape)}
        if s.spec_slope is not None:
            spec = {"type": "normalmap", "normalmap": _spec_normal_map(s), "bsdf": spec}
        lobes.append(spec)
    if coat is not None:
        lobes.append(coat)
    if s.sheen_color is not None and float(np.max(s.sheen_color)) > _BLACK:
        lobes.append({"type": "unibtf_sheen", "rough": float(s.sheen_rough),
                      "color": np.asarray(s.sheen_color, np.float64)})  # not under the coat
    return lobes


def _spec_normal_map(s: MicroSurface) -> np.ndarray:
    """``(R, R, 3)`` in [0, 1]: the specular lobe's normal (the height field's gradient
    plus ``spec_slope``) in the mesh's shading frame (n = the vertex normal, s = dp/du
    made orthogonal to n, t = n x s, as Mitsuba's normalmap reads it), encoded n/2 + 1/2."""
    n = height_normals(np.asarray(s.height, np.float64))  # (R, R, 3)
    slope = np.asarray(s.spec_slope, np.float64)
    ns = np.concatenate([n[..., :2] / n[..., 2:3] - slope, np.ones_like(n[..., :1])], -1)
    ns /= np.linalg.norm(ns, axis=-1, keepdims=True)
    dpdu = np.stack([np.ones_like(n[..., 0]), np.zeros_like(n[..., 0]),
                     -n[..., 0] / n[..., 2]], -1)  # (1, 0, dh/du)
    tangent = dpdu - n * (n * dpdu).sum(-1, keepdims=True)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    bitangent = np.cross(n, tangent)
    local = np.stack([(ns * f).sum(-1) for f in (tangent, bitangent, n)], -1)
    return local * 0.5 + 0.5


def _built(mi, lobe: dict, scale: float) -> dict:
    """A lobe dict with its arrays as bitmaps and its reflectances times ``scale``
    (nested lobes, e.g. a normalmap's, likewise)."""
    d = {}
    for key, val in lobe.items():
        if isinstance(val, dict):
            val = _built(mi, val, scale)
        elif key in ("reflectance", "specular_reflectance", "color"):
            val = _texture(mi, np.asarray(val, np.float64) * scale)
        elif key == "normalmap":
            val = _bitmap(mi, val)
        elif isinstance(val, np.ndarray):
            val = _texture(mi, val)
        d[key] = val
    return d


def _bsdf_dict(mi, s: MicroSurface) -> dict:
    """Sum of the lobes as nested ``blendbsdf`` (weights 1/K, reflectances times K)."""
    lobes = _lobes(mi, s)
    built = [_built(mi, lobe, len(lobes)) for lobe in lobes]
    total = built[0]
    for i, nxt in enumerate(built[1:], start=2):
        # blend(w)(A, B) = (1 - w) A + w B: the running mean of i - 1 lobes, then the i-th
        total = {"type": "blendbsdf", "weight": 1.0 / i, "bsdf_0": total, "bsdf_1": nxt}
    return total


def _scene(mi, surface: MicroSurface, copies: int, max_depth: int):
    import drjit as dr

    pos, nrm, uv, faces = surface_mesh_arrays(np.asarray(surface.height, np.float64), copies)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(_bsdf_dict(mi, surface))
    mesh = mi.Mesh("heightfield", len(pos), len(faces), props=props,
                   has_vertex_normals=True, has_vertex_texcoords=True)
    p = mi.traverse(mesh)
    def cols(a, kind, cls):
        return dr.ravel(cls(*[kind(np.ascontiguousarray(a[:, k])) for k in range(a.shape[1])]))

    f32 = np.float32
    p["vertex_positions"] = cols(pos.astype(f32), mi.Float, mi.Point3f)
    p["vertex_normals"] = cols(nrm.astype(f32), mi.Float, mi.Normal3f)
    p["vertex_texcoords"] = cols(uv.astype(f32), mi.Float, mi.Point2f)
    p["faces"] = cols(faces.astype(np.uint32), mi.UInt32, mi.Vector3u)
    p.update()
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth)},
        "light": {"type": "directional", "direction": [0.0, 0.0, -1.0],
                  "irradiance": {"type": "rgb", "value": 1.0}},
        "heightfield": mesh,
    })


def _call_seed(seed: int, light: int, chunk: int) -> int:
    return (int(seed) * 1_000_003 + light * 7919 + chunk * 104_729) % (1 << 31)


def render_surface_mitsuba(surface: MicroSurface, sampling: Sampling, supersample: int = 1,
                           spp: int = 16, seed: int = 0, max_depth: int = 4,
                           progress: bool = False, threads: int | None = 1) -> np.ndarray:
    """Path-trace ``surface`` at every pair of ``sampling`` with Mitsuba 3.

    Returns ``(T, T, n, 3)`` float32 with ``T = R / supersample`` (R the surface's grid),
    texel rows top-down, each texel the mean of ``spp`` paths through random points of
    its footprint on the reference plane: linear radiance for unit irradiance, with
    Monte Carlo noise, deterministic for a ``seed``. ``max_depth`` is Mitsuba's (2 =
    direct light only). ``threads``: Dr.Jit's thread count while rendering (None: leave
    it); the values do not depend on it.
    """
    r = surface.resolution
    ss = int(supersample)
    if ss < 1 or r % ss:
        raise UnibtfError(f"grid resolution {r} is not a multiple of supersample {supersample}")
    if int(spp) < 1:
        raise UnibtfError(f"spp must be at least 1, got {spp}")
    if int(max_depth) < 2:
        raise UnibtfError(f"max_depth must be at least 2 (direct light), got {max_depth}")
    mi = _mitsuba()
    import drjit as dr

    previous = dr.thread_count()
    if threads:
        dr.set_thread_count(int(threads))
    try:
        return _render(mi, dr, surface, sampling, ss, int(spp), int(seed), int(max_depth),
                       progress)
    finally:
        dr.set_thread_count(previous)


def _render(mi, dr, surface, sampling, ss, spp, seed, max_depth, progress) -> np.ndarray:
    r = surface.resolution
    t_res = r // ss
    texels = t_res * t_res
    n = len(sampling)
    height = np.asarray(surface.height, np.float64)
    theta_max = math.degrees(math.acos(float(min(sampling.light[:, 2].min(),
                                                 sampling.view[:, 2].min()))))
    copies = tile_copies(height, theta_max)
    scene = _scene(mi, surface, copies, max_depth)
    params = mi.traverse(scene)
    integrator = scene.integrator()
    sampler = mi.load_dict({"type": "independent"})
    top = float(height.max()) + 1e-3

    lights_u, light_of_pair = np.unique(np.asarray(sampling.light), axis=0, return_inverse=True)
    light_of_pair = light_of_pair.reshape(-1)
    out = np.zeros((texels, n, 3), np.float32)
    order = np.argsort(light_of_pair, kind="stable")
    groups = np.split(order, np.cumsum(np.bincount(light_of_pair))[:-1])  # pairs per light
    per_call = max(1, MAX_LANES // (texels * spp))  # views per integrator call
    it = range(len(lights_u))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="mitsuba lights", unit="light", leave=False)
    for g in it:
        pairs = groups[g]
        light = lights_u[g]
        up = [0.0, 1.0, 0.0] if abs(light[1]) < 0.9 else [1.0, 0.0, 0.0]
        to_world = mi.Transform4f(mi.ScalarTransform4f().look_at(
            origin=[0.0, 0.0, 0.0], target=[-float(c) for c in light], up=up))
        dr.make_opaque(to_world)  # literals would be folded into (and recompile) the kernel
        params["light.to_world"] = to_world
        params.update()
        for c, s0 in enumerate(range(0, len(pairs), per_call)):
            sel = pairs[s0:s0 + per_call]
            views = np.asarray(sampling.view[sel], np.float64)  # (Vc, 3)
            values = _trace_views(mi, dr, scene, integrator, sampler, views, t_res, spp, top,
                                  _call_seed(seed, g, c))  # (Vc, texels, 3)
            out[:, sel] = values.transpose(1, 0, 2)
    return out.reshape(t_res, t_res, n, 3)


def _trace_views(mi, dr, scene, integrator, sampler, views: np.ndarray, t_res: int, spp: int,
                 top: float, call_seed: int) -> np.ndarray:
    """Mean radiance ``(V, T * T, 3)`` towards each of ``views`` (V, 3) per texel."""
    texels = t_res * t_res
    lanes = len(views) * texels * spp
    vz = np.maximum(views[:, 2], 1e-3)
    start = views * (top / vz)[:, None]  # offset from the plane point to the ray origin
    f32 = np.float32
    vbuf = [mi.Float(np.ascontiguousarray(views[:, k], f32)) for k in range(3)]
    obuf = [mi.Float(np.ascontiguousarray(start[:, k], f32)) for k in range(3)]
    dr.make_opaque(*vbuf, *obuf)  # a one-element array would be a literal: one kernel per view
    # an opaque seed: a literal would be baked into the kernel and recompile it per call
    sampler.seed(dr.opaque(mi.UInt32, call_seed), lanes)
    idx = dr.arange(mi.UInt32, lanes)
    pix = idx // spp
    texel = pix % texels
    vi = pix // texels
    col = mi.Float(texel % t_res)
    row = mi.Float(texel // t_res)
    jitter = sampler.next_2d()
    px = (col + jitter.x) / t_res
    py = 1.0 - (row + jitter.y) / t_res
    d = mi.Vector3f(*[-dr.gather(mi.Float, b, vi) for b in vbuf])
    o = mi.Point3f(px + dr.gather(mi.Float, obuf[0], vi), py + dr.gather(mi.Float, obuf[1], vi),
                   dr.gather(mi.Float, obuf[2], vi))
    ray = mi.RayDifferential3f(mi.Ray3f(o, d))
    # evaluate the rays and the sampler's state first: the path kernel then has the same
    # inputs (and hash) at every call, and Dr.Jit compiles it once
    sampler.schedule_state()
    dr.eval(ray)
    spec, _, _ = integrator.sample(scene, sampler, ray)
    dr.eval(spec)  # one kernel for all three channels
    rgb = np.asarray(spec, np.float64).T  # (lanes, 3)
    rgb = np.where(np.isfinite(rgb), rgb, 0.0)
    return rgb.reshape(len(views), texels, spp, 3).mean(axis=2).astype(np.float32)
