"""Rendering neural materials in Mitsuba 3 (optional extra: ``pip install unibtf[mitsuba]``).

Owns the scene building (`build_scene_dict`: a `SceneSpec` -> a dict for
``mi.load_dict``, with our own plane / cylinder meshes whose uv and tangent frames follow
`unibtf.render.scene`), the render entry point (`render_scene`, path integrator,
wavefront mode, several passes for large images), image output (`write_render`: EXR +
PNG), the full-BTF side of the paper's Fig. 5 (`render_btf_nearest`, `fig5_sheet`) and
the check whether the ``llvm_ad_rgb`` variant loads (`available`, re-exported from
`unibtf.mitsuba_runtime`). The BSDF itself is
`unibtf.render.mitsuba_bsdf` (plugin ``unibtf``).

Uses the ``llvm_ad_rgb`` variant (CPU; Debian ``libllvm19``). Importing this module does
not import Mitsuba; the first call that needs it does.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ..atomic import atomic_output
from ..errors import UnibtfError
from ..mitsuba_runtime import VARIANT, available
from .scene import SceneSpec

__all__ = ["available", "build_scene_dict", "render_scene", "write_render", "plane_obj",
           "cylinder_obj", "render_btf_nearest", "fig5_sheet", "nearest_pairs",
           "scene_hits", "VARIANT"]

MAX_LANES_PER_PASS = 1 << 19
"""Wavefront mode keeps a hidden-width activation per lane (about 0.4 GB per million
lanes): larger renders are split into passes of fewer samples per pixel."""


def _mitsuba():
    """Mitsuba with the variant set and the ``unibtf`` plugin registered."""
    ok, why = available()
    if not ok:
        raise UnibtfError(why)
    import mitsuba as mi

    if mi.variant() != VARIANT:
        mi.set_variant(VARIANT)
    from . import mitsuba_bsdf  # noqa: F401  (registers the plugin)

    return mi


# ------------------------------------------------------------------------ meshes
def _mesh_dir() -> Path:
    d = Path(os.environ.get("UNIBTF_MESH_CACHE", Path(tempfile.gettempdir()) / "unibtf-meshes"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _write_obj(path: Path, positions, normals, uvs, faces) -> Path:
    """Write a triangle OBJ with per-vertex position/uv/normal (same index), atomically."""
    lines = [f"v {p[0]:.9g} {p[1]:.9g} {p[2]:.9g}" for p in positions]
    lines += [f"vt {t[0]:.9g} {t[1]:.9g}" for t in uvs]
    lines += [f"vn {n[0]:.9g} {n[1]:.9g} {n[2]:.9g}" for n in normals]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in f) for f in faces]
    with atomic_output(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


def plane_obj() -> Path:
    """OBJ of the SceneSpec plane: [-1, 1]^2 at z = 0, normal +z, u = (x + 1) / 2,
    v = (y + 1) / 2 (the OBJ's own v, pointing up: Mitsuba's loader stores 1 - v)."""
    path = _mesh_dir() / "plane.obj"
    if not path.is_file():
        pos = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
        uv = (pos[:, :2] + 1) / 2
        nrm = np.tile([0.0, 0.0, 1.0], (4, 1))
        _write_obj(path, pos, nrm, uv, [(0, 1, 2), (0, 2, 3)])
    return path


def cylinder_obj(segments: int = 256) -> Path:
    """OBJ of the SceneSpec cylinder: radius 1 around +y, y in [-1, 1], phi from +z
    towards +x, u = phi / (2 pi), v = (y + 1) / 2, smooth radial normals (so that the
    shading frame is exactly radial / d(position)/du / +y). Open at both ends."""
    path = _mesh_dir() / f"cylinder_{segments}.obj"
    if not path.is_file():
        u = np.arange(segments + 1) / segments  # duplicate seam column at u = 1
        phi = 2 * np.pi * u
        pos, nrm, uv = [], [], []
        for y in (-1.0, 1.0):
            for ui, p in zip(u, phi):
                pos.append((math.sin(p), y, math.cos(p)))
                nrm.append((math.sin(p), 0.0, math.cos(p)))
                uv.append((ui, (y + 1) / 2))
        faces = []
        n = segments + 1
        for j in range(segments):
            a, b, c, d = j, j + 1, n + j + 1, n + j  # bottom j, bottom j+1, top j+1, top j
            faces += [(a, b, c), (a, c, d)]  # counter-clockwise seen from outside
        _write_obj(path, np.array(pos), np.array(nrm), np.array(uv), faces)
    return path


# ------------------------------------------------------------------------ scene
def _unit(v) -> list[float]:
    v = np.asarray(v, dtype=np.float64)
    return (v / np.linalg.norm(v)).tolist()


def unibtf_bsdf_dict(codec, latents: np.ndarray, tiling=(1.0, 1.0), includes_cosine: bool = True,
                     table_weight: float = 0.75, flip_v: bool = True) -> dict:
    """The ``unibtf`` BSDF's dict for a codec and (H, W, k) latent maps."""
    mi = _mitsuba()
    from .mitsuba_bsdf import decoder_properties

    lat = np.ascontiguousarray(latents, dtype=np.float32)
    if lat.ndim != 3 or lat.shape[2] != codec.latent_size:
        raise UnibtfError(f"latents must be (H, W, {codec.latent_size}), got {lat.shape}")
    return {"type": "unibtf", "latents": mi.TensorXf(lat), **decoder_properties(codec),
            "tiling_u": float(tiling[0]), "tiling_v": float(tiling[1]),
            "includes_cosine": bool(includes_cosine), "table_weight": float(table_weight),
            "flip_v": bool(flip_v)}


def build_scene_dict(codec, latents: np.ndarray | None, scene: SceneSpec, *, max_depth: int = 3,
                     spp: int = 16, includes_cosine: bool = True, table_weight: float = 0.75,
                     envmap=None, envmap_scale: float = 1.0, scene_light: bool = True,
                     reconstruction_filter: str = "gaussian", bsdf: dict | None = None,
                     cylinder_segments: int = 256, alpha: bool = False) -> dict:
    """A Mitsuba scene dict for ``scene`` with the neural material on its object.

    latents: (H, W, k). ``bsdf`` replaces the neural material by any Mitsuba BSDF dict
    (e.g. ``{"type": "diffuse"}`` for comparisons; then codec/latents may be None).
    ``envmap``: None, a constant radiance (float or RGB triple) or the path of an
    equirectangular EXR/HDR (Mitsuba ``envmap``), scaled by ``envmap_scale``; it adds to
    the SceneSpec light unless ``scene_light`` is false. ``reconstruction_filter``:
    ``"gaussian"`` (Mitsuba's default) or ``"box"`` (pixel averages, for comparisons).
    """
    mi = _mitsuba()
    if bsdf is None:
        bsdf = unibtf_bsdf_dict(codec, latents, scene.tiling, includes_cosine, table_weight)
    if scene.shape == "plane":
        obj = {"type": "obj", "filename": str(plane_obj())}
    elif scene.shape == "cylinder":
        obj = {"type": "obj", "filename": str(cylinder_obj(cylinder_segments))}
    else:
        if not Path(scene.obj_path).is_file():
            raise UnibtfError(f"{scene.obj_path}: no such mesh file")
        obj = {"type": "obj", "filename": str(scene.obj_path)}
    obj["bsdf"] = bsdf

    cam = scene.camera
    to_world = mi.ScalarTransform4f().look_at(origin=list(map(float, cam.origin)),
                                              target=list(map(float, cam.target)),
                                              up=list(map(float, cam.up)))
    film = {"type": "hdrfilm", "width": int(scene.width), "height": int(scene.height),
            "pixel_format": "rgba" if alpha else "rgb", "component_format": "float32",
            "rfilter": {"type": reconstruction_filter}}
    if cam.orthographic:
        half = cam.ortho_size / 2
        sensor = {"type": "orthographic",
                  "to_world": to_world @ mi.ScalarTransform4f().scale([half, half, 1.0])}
    else:
        sensor = {"type": "perspective", "fov": float(cam.fov_deg), "fov_axis": "x",
                  "to_world": to_world, "near_clip": 1e-3, "far_clip": 1e4}
    sensor["film"] = film
    sensor["sampler"] = {"type": "independent", "sample_count": int(spp)}

    d = {"type": "scene",
         "integrator": {"type": "path", "max_depth": int(max_depth)},
         "sensor": sensor, "object": obj}
    if scene_light:
        lt = scene.light
        if lt.kind == "point":
            d["light"] = {"type": "point", "position": list(map(float, lt.position)),
                          "intensity": {"type": "rgb", "value": float(lt.intensity)}}
        else:
            d["light"] = {"type": "directional", "direction": [-c for c in _unit(lt.direction)],
                          "irradiance": {"type": "rgb", "value": float(lt.intensity)}}
    if envmap is not None:
        if isinstance(envmap, (str, os.PathLike)):
            if not Path(envmap).is_file():
                raise UnibtfError(f"{envmap}: no such environment map")
            d["environment"] = {
                "type": "envmap",
                "filename": str(envmap),
                "scale": float(envmap_scale),
            }
        else:
            rgb = np.broadcast_to(np.asarray(envmap, dtype=np.float64), (3,)) * envmap_scale
            d["environment"] = {
                "type": "constant",
                "radiance": {"type": "rgb", "value": rgb.tolist()},
            }
    return d


class _WavefrontMode:
    """Dr.Jit's symbolic loops/calls off while rendering (the neural BSDF needs it)."""

    def __enter__(self):
        import drjit as dr

        self._old = (dr.flag(dr.JitFlag.SymbolicLoops), dr.flag(dr.JitFlag.SymbolicCalls))
        dr.set_flag(dr.JitFlag.SymbolicLoops, False)
        dr.set_flag(dr.JitFlag.SymbolicCalls, False)
        return self

    def __exit__(self, *exc):
        import drjit as dr

        dr.set_flag(dr.JitFlag.SymbolicLoops, self._old[0])
        dr.set_flag(dr.JitFlag.SymbolicCalls, self._old[1])


def _pass_seed(seed: int, i: int) -> int:
    return (int(seed) * 1_000_003 + i * 7919) % (1 << 31)


def render_loaded(
    mi_scene, spp: int, seed: int = 0, max_lanes: int = MAX_LANES_PER_PASS
) -> np.ndarray:
    """Render an already loaded Mitsuba scene -> (H, W, C) float32, in passes of at most
    ``max_lanes`` samples (equal spp per pass, averaged)."""
    import mitsuba as mi

    w, h = mi_scene.sensors()[0].film().crop_size()
    per_pass = max(1, min(int(spp), max_lanes // max(1, int(w) * int(h))))
    while spp % per_pass:
        per_pass -= 1
    n_pass = spp // per_pass
    acc = None
    with _WavefrontMode():
        for i in range(n_pass):
            img = np.array(
                mi.render(mi_scene, seed=_pass_seed(seed, i), spp=per_pass), dtype=np.float64
            )
            acc = img if acc is None else acc + img
    return (acc / n_pass).astype(np.float32)


def render_scene(codec, latents: np.ndarray, scene: SceneSpec, spp: int = 16, seed: int = 0,
                 max_depth: int = 3, includes_cosine: bool = True, **scene_options) -> np.ndarray:
    """Path-trace ``scene`` with the neural material -> (height, width, 3) float32 linear RGB.

    latents: (H, W, k) maps of ``codec``. max_depth 2 = direct lighting only, 3 = plus one
    bounce. Deterministic for a fixed seed. ``scene_options`` go to `build_scene_dict`
    (envmap, reconstruction_filter, table_weight, bsdf, ...). Pixels where nothing is hit
    get ``scene.background`` (plus any environment seen there).
    """
    if spp < 1:
        raise UnibtfError(f"spp must be at least 1, got {spp}")
    mi = _mitsuba()
    d = build_scene_dict(codec, latents, scene, max_depth=max_depth, spp=spp,
                         includes_cosine=includes_cosine, alpha=True, **scene_options)
    img = render_loaded(mi.load_dict(d), spp, seed)  # (H, W, 4)
    rgb, a = img[..., :3], np.clip(img[..., 3:4], 0, 1)
    bg = np.asarray(scene.background, dtype=np.float32)
    return np.ascontiguousarray(rgb + (1 - a) * bg, dtype=np.float32)


# ------------------------------------------------------------------------ output
def _to_srgb8(rgb: np.ndarray, exposure: float | None) -> np.ndarray:
    if exposure is None:
        scale = float(np.percentile(rgb, 99.5)) or 1.0
        x = rgb / scale
    else:
        x = rgb * (2.0 ** exposure)
    x = np.clip(x, 0, 1)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return (s * 255 + 0.5).astype(np.uint8)


def write_render(image: np.ndarray, out_path: str | os.PathLike,
                 exposure: float | None = None) -> tuple[Path, Path]:
    """Write (H, W, 3) linear RGB as ``OUT.exr`` (float32) and ``OUT.png`` (8-bit sRGB,
    scaled by 2**exposure, or so that the 99.5th percentile is white); atomic.
    ``out_path`` may end in .exr, .png or nothing. Returns (exr, png)."""
    mi = _mitsuba()
    from PIL import Image

    base = Path(out_path)
    if base.suffix.lower() in (".exr", ".png"):
        base = base.with_suffix("")
    exr, png = base.with_suffix(".exr"), base.with_suffix(".png")
    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise UnibtfError(f"image must be (H, W, 3), got {img.shape}")
    with atomic_output(exr) as tmp:
        mi.Bitmap(img, mi.Bitmap.PixelFormat.RGB).write(str(tmp), mi.Bitmap.FileFormat.OpenEXR)
    with atomic_output(png) as tmp:
        Image.fromarray(_to_srgb8(img, exposure)).save(tmp, format="PNG")
    return exr, png


# ------------------------------------------------------- full BTF (Fig. 5)
def nearest_pairs(sampling, lights: np.ndarray, views: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Vectorised `Sampling.nearest_pair`: lights/views (N, 3) -> (N,) pair indices
    (argmax of light . l_i + view . v_i over the measured pairs), in chunks."""
    sl = np.asarray(sampling.light, dtype=np.float32)  # (n, 3)
    sv = np.asarray(sampling.view, dtype=np.float32)
    lights = np.asarray(lights, dtype=np.float32)
    views = np.asarray(views, dtype=np.float32)
    out = np.empty(len(lights), dtype=np.int64)
    for s in range(0, len(lights), chunk):
        score = lights[s:s + chunk] @ sl.T + views[s:s + chunk] @ sv.T  # (c, n)
        out[s:s + chunk] = np.argmax(score, axis=1)
    return out


def scene_hits(scene: SceneSpec, cylinder_segments: int = 256) -> dict:
    """One ray per pixel centre (SceneSpec.camera_rays) against the scene's mesh in
    Mitsuba: returns flat (H*W,) arrays: ``valid``, ``uv`` (N, 2) in unibtf's convention
    (v up), ``position`` (N, 3), ``view``/``light`` (N, 3) local-frame unit vectors, and
    ``irradiance_scale`` (N,) = I / r^2 (point) or E (directional), 0 where shadowed."""
    mi = _mitsuba()
    d = build_scene_dict(None, None, scene, bsdf={"type": "diffuse"}, scene_light=False,
                         cylinder_segments=cylinder_segments)
    s = mi.load_dict(d)
    o, dirs = scene.camera_rays()
    o, dirs = o.reshape(-1, 3), dirs.reshape(-1, 3)

    def vec(a, cls):
        return cls(*[mi.Float(np.ascontiguousarray(a[:, i], dtype=np.float32)) for i in range(3)])

    si = s.ray_intersect(mi.Ray3f(vec(o, mi.Point3f), vec(dirs, mi.Vector3f)))

    def arr(v):
        return np.stack([np.array(c, dtype=np.float64) for c in v], axis=-1)

    valid = np.array(si.is_valid())
    p = arr(si.p)  # (N, 3)
    lt = scene.light
    if lt.kind == "point":
        to_l = np.asarray(lt.position, dtype=np.float64) - p
        r2 = np.maximum((to_l ** 2).sum(-1), 1e-30)
        ldir = to_l / np.sqrt(r2)[:, None]
        scale = float(lt.intensity) / r2
        shadow = si.spawn_ray_to(mi.Point3f(*map(float, lt.position)))
    else:
        ldir = np.broadcast_to(np.asarray(_unit(lt.direction)), p.shape).copy()
        scale = np.full(len(valid), float(lt.intensity))
        shadow = si.spawn_ray(vec(ldir, mi.Vector3f))
    occluded = np.array(s.ray_test(shadow, si.is_valid()))
    frame_s, frame_t, frame_n = arr(si.sh_frame.s), arr(si.sh_frame.t), arr(si.sh_frame.n)
    light = np.stack([(ldir * f).sum(-1) for f in (frame_s, frame_t, frame_n)], axis=-1)
    view = arr(si.wi)  # towards the camera, local frame
    uv = arr(si.uv)
    uv[:, 1] = 1.0 - uv[:, 1]  # Mitsuba's OBJ uv -> unibtf's v up
    ok = valid & (view[:, 2] > 0) & (light[:, 2] > 0) & ~occluded
    return {"valid": valid, "lit": ok, "uv": uv, "position": p, "view": view,
            "light": light, "irradiance_scale": np.where(ok, scale, 0.0)}


def render_btf_nearest(btf, scene: SceneSpec, chunk_texels: int = 256) -> np.ndarray:
    """Direct lighting of the full BTF on ``scene``, one ray per pixel centre: the texel
    nearest to the hit's uv (times tiling) and the measured pair nearest to the local
    (light, view) -> (height, width, 3) float32 linear RGB (value * I / r^2)."""
    hits = scene_hits(scene)
    n = len(hits["valid"])
    out = np.zeros((n, 3), np.float64)
    lit = np.nonzero(hits["lit"])[0]
    if len(lit):
        uv = hits["uv"][lit] * np.asarray(scene.tiling, dtype=np.float64)
        cols = np.floor(uv[:, 0] * btf.width).astype(np.int64) % btf.width
        rows = np.floor((1.0 - uv[:, 1]) * btf.height).astype(np.int64) % btf.height
        pairs = nearest_pairs(btf.sampling, hits["light"][lit], hits["view"][lit])
        texel = rows * btf.width + cols
        uniq, inverse = np.unique(texel, return_inverse=True)
        values = np.empty((len(lit), 3), np.float64)
        for s in range(0, len(uniq), chunk_texels):
            group = uniq[s:s + chunk_texels]
            abrdfs = btf.texels(group // btf.width, group % btf.width)  # (c, n, 3)
            sel = np.nonzero((inverse >= s) & (inverse < s + len(group)))[0]
            values[sel] = abrdfs[inverse[sel] - s, pairs[sel]]
        out[lit] = values * hits["irradiance_scale"][lit, None]
    img = out.reshape(scene.height, scene.width, 3)
    bg = np.asarray(scene.background, dtype=np.float64)
    img = np.where(hits["valid"].reshape(scene.height, scene.width, 1), img, bg)
    return img.astype(np.float32)


def fig5_sheet(btf, codec, latents: np.ndarray, out_png: str | os.PathLike,
               scene: SceneSpec | None = None, spp: int = 16, seed: int = 0,
               title: str | None = None, exposure: float | None = None) -> dict:
    """The paper's Fig. 5 for one material: full BTF (nearest texel, nearest measured pair)
    beside the decoded latents rendered in Mitsuba (direct light), on a cylinder, plus a
    false-colour absolute difference. Writes ``out_png`` (and the two renders as EXR
    beside it); returns {"btf", "decoded"} images and the paths."""
    from PIL import Image, ImageDraw

    if scene is None:
        from .scene import CameraSpec, LightSpec

        scene = SceneSpec(shape="cylinder", width=256, height=256,
                          camera=CameraSpec(origin=(0.0, 0.0, 4.5), target=(0.0, 0.0, 0.0),
                                            up=(0.0, 1.0, 0.0), fov_deg=30.0),
                          light=LightSpec(kind="point", position=(2.0, 1.5, 4.0), intensity=20.0))
    ref = render_btf_nearest(btf, scene)
    dec = render_scene(codec, latents, scene, spp=spp, seed=seed, max_depth=2,
                       reconstruction_filter="box")
    out_png = Path(out_png)
    base = out_png.with_suffix("")
    write_render(ref, base.with_name(base.name + "_btf"), exposure)
    write_render(dec, base.with_name(base.name + "_decoded"), exposure)
    if exposure is None:
        scale = float(np.percentile(ref, 99.5)) or 1.0
        exposure = -math.log2(scale)
    err = np.abs(dec - ref).mean(axis=-1)
    emax = float(np.percentile(err, 99.5)) or 1.0
    import matplotlib

    heat = (matplotlib.colormaps["inferno"](np.clip(err / emax, 0, 1))[..., :3] * 255).astype(
        np.uint8
    )
    tiles = [_to_srgb8(ref, exposure), _to_srgb8(dec, exposure), heat]
    labels = ["full BTF (nearest pair)", "decoded (Mitsuba)", f"|difference|, max {emax:.3g}"]
    h, w = scene.height, scene.width
    pad, top = 8, 24 + (18 if title else 0)
    sheet = Image.new("RGB", (3 * w + 4 * pad, h + top + pad), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((pad, 4), title, fill=(0, 0, 0))
    for i, (t, lab) in enumerate(zip(tiles, labels)):
        x = pad + i * (w + pad)
        sheet.paste(Image.fromarray(t), (x, top))
        draw.text((x, top - 16), lab, fill=(0, 0, 0))
    with atomic_output(out_png) as tmp:
        sheet.save(tmp, format="PNG")
    return {"btf": ref, "decoded": dec, "png": out_png}
