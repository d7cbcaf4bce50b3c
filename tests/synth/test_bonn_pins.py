"""The seven Bonn classes' draws are pinned: adding classes or renderer features must not
change a single bit of them (the database and Table 1 depend on them).

Each pin is the sha256 of ``make_material(class, index, texels=16).values`` as float32
bytes (every class's validation draw 12, three train draws, one sparse scan), recorded
before the new classes and lobes were added (generator version 2). A change here means
every database built before it no longer matches its generator: bump ``GENERATOR_VERSION``
and rebuild, or find the change that leaked into the old lobes.

The bytes depend on the ISA of torch's CPU kernels (``torch.backends.cpu.
get_cpu_capability()``): under its AVX-512 kernels 0.02 % of the values differ from the
AVX2 kernels' in the last bit (relative 3e-7, measured on wood12; the sparse scan not at
all), so the pins are kept per capability (`PINS_BY_CAPABILITY`: AVX2, recorded in
sessions 1-12, and AVX512, recorded 2026-12-25). The in-process test checks the running
capability's; a second test checks every capability this CPU can run in a subprocess
(``ATEN_CPU_CAPABILITY``), so that an AVX-512 machine checks the AVX2 pins too. A platform
with other float32 kernels (another architecture, a capability without pins) skips,
saying so.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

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
"""The pins under torch's AVX2 kernels (sessions 1-12's machines)."""

PINS_AVX512: dict[tuple[str, int, str], str] = {
    ("wood", 1, "rings81"): "7dc74bb76d014ab129943ce5b1c4cebc22bc2c09d642de2e59bba1110f7648f6",
    ("wood", 12, "rings81"): "c9dae1e535f327a79b6d44ef0e7284c233b36474431f75562b72873f473b2db3",
    (
        "wallpaper",
        12,
        "rings81",
    ): "504b5f8c563a9fae8a8724c1ff3699a897713f8366dabc17f1b08ed097a67687",
    ("stone", 12, "rings81"): "dd125e0b7c6172b4ceb85cd311bba6dd6ae63f624f0cdf5e275e5f2333021ef4",
    ("leather", 12, "rings81"): "e11cc68680f1aa8ba11cc2721c946d1e25fbae7fe54c7e58013618b8bb894ffb",
    ("felt", 1, "rings81"): "ff2df82c80c9773762f715ba7cdc7671be79adb1e4bd585fb782d6913de8428c",
    ("felt", 12, "rings81"): "f1df675ed68fa3d104fba0abeb1bfa72a0f11b92f26508e804e5003494092aa1",
    ("carpet", 12, "rings81"): "0b7173317da5cee3a6219743bfe1ecbc04f9264f0709b93aa20b207bf9a4b021",
    ("fabric", 1, "rings81"): "c9914f57ac3c7c3f824efd150b4d3590f409cbf9965136335ce3d7727bd438ff",
    ("fabric", 12, "rings81"): "a196f27d4abec8bf86908cb75341428ac7f5570bcd1ef31cc4c5392f1d9804e2",
    ("fabric", 5, "sparse64-1"): "3909c3e5bcbe164944d2aee565cec7f3f66d6660c13e217fef5833e18038c762",
}
"""The same draws under torch's AVX-512 kernels (recorded 2026-12-25 on an AMD EPYC)."""

PINS_BY_CAPABILITY = {"AVX2": PINS, "AVX512": PINS_AVX512}
"""``torch.backends.cpu.get_cpu_capability()`` -> its pins."""


def _digest(values: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(values, np.float32).tobytes()).hexdigest()


def test_pins_cover_every_bonn_class_and_the_generator_version_is_2():
    assert {c for c, _, _ in PINS} == set(CLASSES)
    assert all(set(p) == set(PINS) for p in PINS_BY_CAPABILITY.values())
    assert GENERATOR_VERSION == 2


def _draw(key: tuple[str, int, str]) -> np.ndarray:
    material_class, index, sampling = key
    s = Sampling.sparse(64, 1) if sampling == "sparse64-1" else None
    return make_material(material_class, index, texels=16, sampling=s).values


def _running_pins() -> dict[tuple[str, int, str], str]:
    capability = torch.backends.cpu.get_cpu_capability()
    if capability not in PINS_BY_CAPABILITY:
        pytest.skip(f"no pins for torch's {capability!r} CPU kernels (pinned: "
                    f"{sorted(PINS_BY_CAPABILITY)})")
    return PINS_BY_CAPABILITY[capability]


@pytest.mark.parametrize("key", sorted(PINS), ids=lambda k: f"{k[0]}{k[1]:02d}-{k[2]}")
def test_bonn_draw_is_bit_identical(key):
    pins = _running_pins()
    material_class, index, sampling = key
    assert _digest(_draw(key)) == pins[key], (
        f"{material_class}{index:02d} at {sampling} changed its bytes under torch's "
        f"{torch.backends.cpu.get_cpu_capability()} kernels: the Bonn draws must stay "
        "bit-identical (see this module's docstring)")


_DIGESTS_SCRIPT = """
import json, sys, torch
sys.path.insert(0, sys.argv[1])
from test_bonn_pins import PINS, _digest, _draw
print(json.dumps([torch.backends.cpu.get_cpu_capability(),
                  {",".join(map(str, k)): _digest(_draw(k)) for k in sorted(PINS)}]))
"""


@pytest.mark.parametrize("capability", sorted(PINS_BY_CAPABILITY))
def test_every_capability_this_cpu_runs_keeps_its_pins(capability):
    """Each pinned capability this CPU supports, in a fresh process that asks torch for
    it: the AVX2 pins hold on an AVX-512 machine too (under torch's AVX2 kernels)."""
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability.lower(), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _DIGESTS_SCRIPT, os.path.dirname(__file__)],
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    ran, digests = json.loads(done.stdout.strip().splitlines()[-1])
    if ran != capability:
        pytest.skip(f"this CPU runs torch's {ran} kernels, not {capability}")
    pins = PINS_BY_CAPABILITY[capability]
    changed = sorted(k for k in pins if digests[",".join(map(str, k))] != pins[k])
    assert not changed, f"changed under torch's {capability} kernels: {changed}"
