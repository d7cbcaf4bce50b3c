"""Whether Mitsuba 3 runs here: the one variant unibtf uses and the check that it loads.

Mitsuba is an optional extra (``pip install unibtf[mitsuba]``) used at two layers: the
synthetic database renders procedural materials with it (`unibtf.synth`) and the
renderer draws neural materials with it (`unibtf.render.mitsuba`). Both ask this module,
which imports nothing of unibtf, so the data layer does not import the renderer.
Importing it does not import Mitsuba; `available` does, once (cached).
"""

from __future__ import annotations

import functools

__all__ = ["VARIANT", "available"]

VARIANT = "llvm_ad_rgb"
"""The CPU variant (LLVM backend; Debian ``libllvm19``)."""


@functools.lru_cache(maxsize=1)
def available() -> tuple[bool, str]:
    """Whether Mitsuba's ``llvm_ad_rgb`` variant loads here, and why not."""
    try:
        import mitsuba as mi
    except Exception as e:  # ImportError, or a broken binary
        return False, f"mitsuba is not installed ({e}); pip install 'unibtf[mitsuba]'"
    try:
        mi.set_variant(VARIANT)
        mi.Float(1.0) + 1.0  # forces the LLVM backend to initialise
    except Exception as e:
        return False, (f"mitsuba variant {VARIANT} does not load ({e}); it needs LLVM "
                       "(Debian: apt-get install libllvm19)")
    return True, f"mitsuba {mi.__version__}, variant {VARIANT}"
