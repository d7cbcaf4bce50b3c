"""docs/img/synth_classes.png: every procedural class, several draws, both sources.

One row per class of `unibtf.synth.ALL_CLASSES`: draws 1..4 from our renderer with the
light at 45 degrees and the view from above, then draw 1 under a grazing light (75
degrees) seen at 45 degrees, then the same two pairs of draw 1 path traced by Mitsuba 3
(`--source mitsuba`). Each tile is rendered at just its one (light, view) pair, so the
figure costs seconds per class. Tone mapping: Reinhard at an exposure set per row from
the row's first tile, sRGB.

    .venv/bin/python docs/img/make_synth_figures.py            # writes docs/img/synth_classes.png
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

PAIRS = {"L45 V0": ((45.0, 0.0), (0.0, 0.0)), "L75 V45": ((75.0, 180.0), (45.0, 0.0))}


def tile(material_class: str, index: int, pair: str, texels: int, source: str, spp: int):
    from unibtf import Sampling
    from unibtf.sampling import directions_from_degrees
    from unibtf.synth import make_material

    (tl, pl), (tv, pv) = PAIRS[pair]
    s = Sampling.from_vectors(directions_from_degrees([tl], [pl]),
                              directions_from_degrees([tv], [pv]), name="one pair")
    m = make_material(material_class, index, texels=texels, sampling=s, source=source, spp=spp)
    return m.values[:, :, 0]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("synth_classes.png"))
    p.add_argument("--texels", type=int, default=32)
    p.add_argument("--spp", type=int, default=64)
    p.add_argument("--no-mitsuba", action="store_true", help="leave out the Mitsuba columns")
    a = p.parse_args()
    import torch
    from PIL import Image, ImageDraw

    from unibtf.synth import ALL_CLASSES
    from unibtf.synth.preview import tone_map

    torch.set_num_threads(1)
    columns = [("synth", i, "L45 V0") for i in (1, 2, 3, 4)] + [("synth", 1, "L75 V45")]
    if not a.no_mitsuba:
        columns += [("mitsuba", 1, "L45 V0"), ("mitsuba", 1, "L75 V45")]
    px, label_w, head_h, gap = 96, 80, 30, 3
    width = label_w + len(columns) * (px + gap)
    sheet = Image.new("RGB", (width, head_h + len(ALL_CLASSES) * (px + gap)), (28, 28, 28))
    draw = ImageDraw.Draw(sheet)
    for j, (source, index, pair) in enumerate(columns):
        draw.text((label_w + j * (px + gap) + 2, 2), f"{source} #{index}", fill=(230, 230, 230))
        draw.text((label_w + j * (px + gap) + 2, 15), pair, fill=(180, 180, 180))
    t0 = time.perf_counter()
    for r, c in enumerate(ALL_CLASSES):
        y0 = head_h + r * (px + gap)
        draw.text((4, y0 + px // 2 - 6), c, fill=(230, 230, 230))
        exposure = None
        for j, (source, index, pair) in enumerate(columns):
            img = tile(c, index, pair, a.texels, source, a.spp)
            if exposure is None:
                exposure = 0.6 / max(float(np.mean(img)), 1e-6)
            im = Image.fromarray(tone_map(img, exposure)).resize((px, px), Image.NEAREST)
            sheet.paste(im, (label_w + j * (px + gap), y0))
        print(f"{c}: {time.perf_counter() - t0:.0f} s", flush=True)
    sheet.save(a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
