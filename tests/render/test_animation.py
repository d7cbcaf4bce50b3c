"""The light on a circle and the GIF writer."""

from __future__ import annotations

import numpy as np
from PIL import Image

from unibtf.render.animation import circle_light_scenes, render_animation
from unibtf.render.scene import LightSpec, SceneSpec


def test_light_moves_on_a_circle_around_z():
    scene = SceneSpec(light=LightSpec(position=(1.5, -1.0, 3.0)))
    scenes = circle_light_scenes(scene, 8)
    pos = np.array([s.light.position for s in scenes])
    np.testing.assert_allclose(pos[0], (1.5, -1.0, 3.0), atol=1e-12)
    np.testing.assert_allclose(np.hypot(pos[:, 0], pos[:, 1]), np.hypot(1.5, 1.0), atol=1e-12)
    np.testing.assert_allclose(pos[:, 2], 3.0)
    np.testing.assert_allclose(pos[2, :2], (1.0, 1.5), atol=1e-12)  # a quarter turn
    d = circle_light_scenes(SceneSpec(light=LightSpec(kind="directional", direction=(1, 0, 1))), 4)
    np.testing.assert_allclose(d[1].light.direction, (0, 1, 1), atol=1e-12)


def test_animation_writes_frames_and_gif(tmp_path):
    def render(sc):  # brightness follows the light's x: frames differ
        return np.full((6, 8, 3), 1.0 + sc.light.position[0], dtype=np.float32)

    paths = render_animation(render, SceneSpec(), 5, tmp_path / "frames", tmp_path / "a.gif")
    assert [p.name for p in paths] == [f"frame_{i:03d}.png" for i in range(5)] + ["a.gif"]
    gif = Image.open(tmp_path / "a.gif")
    assert gif.n_frames == 5 and gif.size == (8, 6)
    first = np.asarray(Image.open(paths[0]))
    third = np.asarray(Image.open(paths[2]))
    assert first.mean() > third.mean()  # one exposure for all frames
