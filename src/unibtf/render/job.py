"""One render request from the command line to files: `render_material_files`.

Builds the `SceneSpec` for a shape / light / camera choice (`default_scene`), renders the
neural material with the builtin renderer (`point_light`) or Mitsuba 3
(`unibtf.render.mitsuba`, imported only when asked for), optionally the same scene from
the original BTF beside it (Fig. 5 style, neural left, measured right), or a light
moving on a circle (`animation`), and writes PNG (tone-mapped) or EXR (linear).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ParameterError, UnibtfError
from .scene import CameraSpec, LightSpec, SceneSpec

__all__ = ["default_scene", "render_material_files", "RenderOutputs", "relative_rmse"]


def default_scene(shape: str = "plane", light: str = "point", camera: str = "perspective",
                  width: int = 256, height: int = 256, tiling=(1.0, 1.0),
                  light_position=None, light_direction=None, intensity: float | None = None
                  ) -> SceneSpec:
    """The scenes of the docs and the CLI: a plane seen obliquely, or an upright cylinder."""
    if camera not in ("perspective", "orthographic"):
        raise UnibtfError(f"camera must be 'perspective' or 'orthographic', got {camera!r}")
    ortho = camera == "orthographic"
    if shape == "cylinder":
        cam = CameraSpec(origin=(0.0, 1.2, 5.4), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0),
                         fov_deg=31.0, orthographic=ortho, ortho_size=2.6)
        pos, dirn = (2.0, 1.5, 3.0), (0.5, 0.4, 1.0)
    else:
        cam = CameraSpec(orthographic=ortho, ortho_size=2.6)
        pos, dirn = (1.5, -1.0, 3.0), (0.4, -0.3, 1.0)
    kind_intensity = 10.0 if light == "point" else 1.0
    lt = LightSpec(kind=light, position=tuple(light_position or pos),
                   direction=tuple(light_direction or dirn),
                   intensity=float(kind_intensity if intensity is None else intensity))
    tiling = tuple(float(t) for t in tiling)
    if len(tiling) == 1:
        tiling = (tiling[0], tiling[0])
    if len(tiling) != 2:
        raise UnibtfError(f"tiling takes one or two numbers (u, v), got {tiling}")
    return SceneSpec(shape=shape, width=width, height=height, tiling=tiling, camera=cam, light=lt)


def relative_rmse(a: np.ndarray, b: np.ndarray) -> float:
    """RMSE(a, b) / mean(b) over pixels where either is non-zero."""
    sel = (np.abs(a).sum(-1) > 0) | (np.abs(b).sum(-1) > 0)
    if not sel.any():
        return 0.0
    return float(np.sqrt(np.mean((a[sel] - b[sel]) ** 2)) / max(float(b[sel].mean()), 1e-12))


MAX_FRAMES = 3600
"""Most frames of an animation (5 minutes at 12 fps)."""
MAX_ANIMATION_PIXELS = 1 << 28
"""Most frames x width x height: all frames stay in memory for one common exposure
(float32 RGB: 3 GiB at this bound)."""


def _check_render_arguments(scene: SceneSpec, animate, exposure_stops, spp) -> None:
    """Refuse numbers that would render nothing useful or allocate without bound."""
    if isinstance(animate, bool) or not isinstance(animate, (int, np.integer)) \
            or not 0 <= animate <= MAX_FRAMES:
        raise UnibtfError(f"animate takes a frame count in 0..{MAX_FRAMES} (0: a still image), "
                          f"got {animate}")
    if animate * scene.width * scene.height > MAX_ANIMATION_PIXELS:
        raise UnibtfError(f"{animate} frames of {scene.width} x {scene.height} are more than "
                          f"{MAX_ANIMATION_PIXELS:,} pixels in all; use fewer or smaller frames")
    if exposure_stops is not None and not np.isfinite(exposure_stops):
        raise UnibtfError(f"exposure must be a finite number of stops, got {exposure_stops}")
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or not 1 <= spp <= 1 << 16:
        raise UnibtfError(f"spp must be a whole number in 1..65536, got {spp}")


@dataclass
class RenderOutputs:
    """The files a render job wrote and the notes it prints."""

    paths: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _renderer(engine: str, codec, latents, mip: bool, spp: int, seed: int):
    if engine == "builtin":
        from .point_light import render_point_light

        return lambda sc: render_point_light(codec, latents, sc, mip=mip)
    if engine == "mitsuba":
        try:
            from . import mitsuba as mitsuba_engine
        except ImportError as e:
            raise ParameterError("engine", f"{ParameterError.NAME} mitsuba: the Mitsuba renderer "
                                           f"is not installed ({e})") from None
        ok, reason = mitsuba_engine.available()
        if not ok:
            raise ParameterError(
                "engine", f"{ParameterError.NAME} mitsuba is unavailable: {reason}"
            )
        return lambda sc: mitsuba_engine.render_scene(codec, latents, sc, spp=spp, seed=seed,
                                                      max_depth=2)
    raise UnibtfError(f"engine must be 'builtin' or 'mitsuba', got {engine!r}")


def render_material_files(out: str | Path, scene: SceneSpec, codec=None, latents=None, btf=None,
                          engine: str = "builtin", mip: bool = True, compare: bool = False,
                          reference_only: bool = False, animate: int = 0,
                          exposure_stops: float | None = None, spp: int = 16, seed: int = 0,
                          progress: bool = False) -> RenderOutputs:
    """Render and write. ``out`` ends in .png or .exr (animations: .gif, or a .png whose
    stem names the frame folder). ``compare``: neural | measured side by side (needs
    ``btf``); ``reference_only``: the measured BTF alone."""
    from .point_light import render_btf_reference
    from .tonemap import write_image

    out = Path(out)
    res = RenderOutputs()
    _check_render_arguments(scene, animate, exposure_stops, spp)
    if latents is not None:  # in-memory maps too (files were checked when read)
        from ..latent_io import check_latent_values

        check_latent_values(np.asarray(latents))
    exposure = None if exposure_stops is None else 2.0 ** exposure_stops
    if compare and reference_only:
        raise ParameterError("compare", f"{ParameterError.NAME} (neural | measured) and "
                             f"{ParameterError.name_of('reference_only')} (measured only) "
                             "exclude each other; choose one")
    if (compare or reference_only) and btf is None:
        raise UnibtfError("a reference render needs a BTF input (not a latent-map file)")
    if reference_only:
        neural = None
    else:
        if codec is None or latents is None:
            raise UnibtfError("rendering a neural material needs a model and latent maps")
        neural = _renderer(engine, codec, latents, mip, spp, seed)

    def frame(sc: SceneSpec) -> np.ndarray:
        if reference_only:
            return render_btf_reference(btf, sc)
        img = neural(sc)
        if compare:
            ref = render_btf_reference(btf, sc)
            img = np.concatenate([img, ref], axis=1)
        return img

    if animate:
        from .animation import render_animation

        gif = out if out.suffix.lower() == ".gif" else out.with_suffix(".gif")
        frames_dir = out.with_suffix("") if out.suffix.lower() != ".gif" else \
            out.with_name(out.stem + "_frames")
        res.paths = render_animation(frame, scene, animate, frames_dir, gif, exposure=exposure,
                                     progress=progress)
        return res
    img = frame(scene)
    if not np.isfinite(img).all():
        raise UnibtfError("the render contains NaN or Inf values")
    used = write_image(out, img, exposure)
    res.paths.append(out)
    if used is not None:
        res.notes.append(f"exposure x{used:.3g} ({np.log2(used):+.2f} stops)")
    if compare:
        w = scene.width
        res.notes.append(f"neural vs measured: relative RMSE "
                         f"{relative_rmse(img[:, :w], img[:, w:]):.4f}")
    return res
