"""The seven Bonn classes' draws are pinned: adding classes or renderer features must not
change a single bit of them (the database and Table 1 depend on them).

Each pin is the sha256 of ``make_material(class, index, texels=16).values`` as float32
bytes (every class's validation draw 12, three train draws, one sparse scan), recorded
before the new classes and lobes were added (generator version 2). A change here means
every database built before it no longer matches its generator: bump ``GENERATOR_VERSION``
and rebuild, or find the change that leaked into the old lobes. The hashes were recorded
on x86-64 (numpy's pocketfft, torch's CPU kernels); a platform whose float32 kernels round
differently would differ in the last bits, and fail here.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from unibtf import Sampling
from unibtf.synth import CLASSES, make_material
from unibtf.synth.material import GENERATOR_VERSION

PINS: dict[tuple[str, int, str], str] = {
    ("wood", 1, "rings81"): "200dedf434493c2e6436e2b86e9fcb27ee6940496422a139dcfc6cbefa858a67",
    ("wood", 12, "rings81"): "6bd0344f8f8ffc516df33f0edfc6f2b63b809f76c7e377fe5a67bc70e17a56aa",
    (
        "wallpaper",
        12,
        "rings81",
    ): "0862665df1e60c562306bdcff283e0feac80da6037a251a2ecb14aabb25e5902",
    ("stone", 12, "rings81"): "6f383451a7ac3d88fd17ca1e6a15bfbfacb6274c9380d2faf3f397e35e886fdb",
    ("leather", 12, "rings81"): "7c25e3cd1c350d4333d7604de5c4f3b0de6b3d98b2b9d45c9553d89f2cb8816d",
    ("felt", 1, "rings81"): "b38c03dd0d810cfae18836b7045a66b3f5511c20dbc78e158bd0f1638d6f906f",
    ("felt", 12, "rings81"): "ed9cc7346007f8161e15eae99bd9285309e223aed3ead8abac9b70424dd06138",
    ("carpet", 12, "rings81"): "d741eaa62e2e517f163013f945bf1e15c7d3478bda6780720298e613eeb04670",
    ("fabric", 1, "rings81"): "05cc6e9130712ebd8dbfdf39560e8c5d8ba652127ce991c765e3694bc7443bd8",
    ("fabric", 12, "rings81"): "df52d1f8da0214ff7dce1f8d4bc26b82a958062b0828ecac3672fbc084383370",
    ("fabric", 5, "sparse64-1"): "3909c3e5bcbe164944d2aee565cec7f3f66d6660c13e217fef5833e18038c762",
}


def _digest(values: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(values, np.float32).tobytes()).hexdigest()


def test_pins_cover_every_bonn_class_and_the_generator_version_is_2():
    assert {c for c, _, _ in PINS} == set(CLASSES)
    assert GENERATOR_VERSION == 2


@pytest.mark.parametrize("key", sorted(PINS), ids=lambda k: f"{k[0]}{k[1]:02d}-{k[2]}")
def test_bonn_draw_is_bit_identical(key):
    material_class, index, sampling = key
    s = Sampling.sparse(64, 1) if sampling == "sparse64-1" else None
    values = make_material(material_class, index, texels=16, sampling=s).values
    assert _digest(values) == PINS[key], (
        f"{material_class}{index:02d} at {sampling} changed its bytes: the Bonn draws must stay "
        "bit-identical (see this module's docstring)")
