"""A light moving on a circle: frames (PNG) and a looping GIF (pillow).

`circle_light_scenes(scene, frames)` puts the light on a horizontal circle around the
world z axis (for a point light: at the current light's radius from the axis and
height; for a directional light: the direction rotated about z), starting at the
current light. `render_animation` renders every frame with one renderer call each,
tone-maps all frames with one exposure (from the brightest frame), and writes
``frame_000.png`` ... into a folder and the GIF, each atomically.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable

import numpy as np

from ..atomic import atomic_output
from .scene import SceneSpec
from .tonemap import auto_exposure, tonemap, write_png

__all__ = ["circle_light_scenes", "render_animation"]


def circle_light_scenes(scene: SceneSpec, frames: int) -> list[SceneSpec]:
    """``frames`` copies of ``scene`` with the light rotated by 360 / frames degrees each."""
    out = []
    lt = scene.light
    base = np.asarray(lt.position if lt.kind == "point" else lt.direction, dtype=np.float64)
    for i in range(frames):
        a = 2 * np.pi * i / frames
        c, s = np.cos(a), np.sin(a)
        p = (c * base[0] - s * base[1], s * base[0] + c * base[1], base[2])
        field = "position" if lt.kind == "point" else "direction"
        light = dataclasses.replace(lt, **{field: tuple(float(x) for x in p)})
        out.append(dataclasses.replace(scene, light=light))
    return out


def render_animation(render: Callable[[SceneSpec], np.ndarray], scene: SceneSpec, frames: int,
                     frames_dir: str | os.PathLike | None, gif_path: str | os.PathLike,
                     fps: float = 12.0, exposure: float | None = None,
                     progress: bool = False) -> list[Path]:
    """Render ``frames`` frames with ``render(scene) -> (H, W, 3)`` and write them.

    Returns the written paths (frames, then the GIF).
    """
    from PIL import Image

    scenes = circle_light_scenes(scene, frames)
    if progress:
        from tqdm import tqdm

        scenes = tqdm(scenes, desc="frames", unit="frame")
    images = [render(s) for s in scenes]
    if exposure is None:
        exposure = min(auto_exposure(img) for img in images)
    written = []
    if frames_dir is not None:
        frames_dir = Path(frames_dir)
        frames_dir.mkdir(parents=True, exist_ok=True)
        for i, img in enumerate(images):
            p = frames_dir / f"frame_{i:03d}.png"
            write_png(p, img, exposure)
            written.append(p)
    pil = [Image.fromarray(tonemap(img, exposure)) for img in images]
    with atomic_output(gif_path) as tmp:
        pil[0].save(tmp, format="GIF", save_all=True, append_images=pil[1:],
                    duration=int(round(1000 / fps)), loop=0)
    written.append(Path(gif_path))
    return written
