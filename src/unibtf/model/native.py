"""Native CPU kernels: building, loading and calling the `unibtf` torch operators.

Owns the optional C++ side of the model's hot paths (``csrc/``): building it once per
machine through ``torch.utils.cpp_extension`` into a cache directory (at install:
``make install`` prints `describe()`, which builds; else on first use), loading it as
torch operators in the ``unibtf`` namespace, registering their fake (meta) kernels and
the training loss's autograd formula, choosing the instruction-set variant, and the
typed calls the model's hot paths use: the decoder (`NativeKernels.decode`, op
``unibtf::decode``), the basis decoder (inference only: `NativeKernels.decode_basis`, op
``unibtf::decode_basis``, on s(light), s(view); `NativeKernels.decode_basis_features`,
op ``unibtf::decode_basis_features``, on a feature matrix [N, F] the caller computed for
any direction encoding, `unibtf.model.decoder.direction_features`), the decoder's
training loss and gradients (`NativeKernels.decoder_loss`, op ``unibtf::decoder_loss``),
and a GEMM with bias and ReLU fused (`NativeKernels.gemm`, ops ``unibtf::gemm`` /
``unibtf::gemm_into``: the angular MLP, `unibtf.model.dense_mlp`, and the encoder's
pooling), plus the FMA peak loop for the benchmarks.

One build runs on every x86-64 CPU: the kernels are compiled once per instruction set
(``generic``: the baseline; ``avx2``: AVX2 + FMA, 16 ymm registers; ``avx512``: 32 zmm
registers) and the best one this CPU runs is chosen at load. ``UNIBTF_NATIVE_ISA`` forces
one (`native_kernels()` raises `UnibtfError` where the CPU lacks it); `select_isa`
changes it in the process (tests, benchmarks). `describe()` says which one runs.

Because they are operators with schemas and fake kernels, ``torch.compile``,
``make_fx`` and FakeTensorMode see through them (shapes and dtypes without running
them); ``unibtf::decoder_loss`` is differentiable (its gradients are computed in the
forward and scaled by the incoming gradient in the backward).

Threads: a call splits its rows into ``threads`` contiguous parts on torch's intra-op
threads (``at::parallel_for``; `NativeKernels.openmp` stays True for the callers that
used to check it).

Everything here is optional. Without a C++ compiler or ninja, where the build fails, or
with ``UNIBTF_NATIVE=0`` in the environment, `native_kernels()` returns None and callers
keep their torch path; `native_unavailable_reason()` says why. ``UNIBTF_CACHE_DIR``
moves the cache (default ``~/.cache/unibtf``); ``CXX`` picks the compiler.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import torch

from ..errors import UnibtfError

try:
    import fcntl
except ImportError:  # not POSIX: no lock across processes
    fcntl = None

__all__ = ["NativeKernels", "DecoderKernelWeights", "BasisKernelWeights", "native_kernels",
           "native_unavailable_reason", "describe", "select_isa", "ISA_ENV"]

CSRC = Path(__file__).with_name("csrc")
SOURCES = ("ops.cpp", "kernels_generic.cpp", "kernels_avx2.cpp", "kernels_avx512.cpp")
HEADERS = ("kernels.h", "kernels_impl.h")
CFLAGS = ("-O3", "-ffp-contract=fast")
NAME = "unibtf_native"
ISA_ENV = "UNIBTF_NATIVE_ISA"
MAX_LAYERS = 16
"""Most Linear layers one MLP of a native call may have (``kMaxLayers`` in csrc/kernels.h):
a deeper decoder decodes on the torch path."""

_lock = threading.Lock()
_state: dict = {}  # "kernels": NativeKernels | None, "reason": str | None, "error": str
_registered = False  # the fake kernels and the autograd formula (once per process)


def _cache_dir() -> Path:
    base = os.environ.get("UNIBTF_CACHE_DIR")
    if base:
        return Path(base)
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return home / "unibtf"


def _compiler() -> str | None:
    cxx = os.environ.get("CXX") or "c++"
    return shutil.which(cxx) or (cxx if Path(cxx).is_file() else None)


def build_directory() -> Path:
    """Where the extension is built: per torch version, Python version and machine type
    (cpp_extension rebuilds there when a source or a flag changes)."""
    tag = f"torch{torch.__version__.split('+')[0]}-py{sys.version_info[0]}{sys.version_info[1]}-" \
          f"{platform.machine()}"
    return _cache_dir() / "torch_extensions" / f"{NAME}-{tag}"


@contextlib.contextmanager
def _ninja_on_path():
    """cpp_extension runs ``ninja`` from PATH; the pip package's lies beside the venv's
    Python, which is not on PATH when that Python is run directly."""
    old = os.environ.get("PATH", "")
    try:
        import ninja  # noqa: F401 (the pip package: its BIN_DIR holds the binary)
        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + old
    except (ImportError, AttributeError):
        pass
    try:
        yield
    finally:
        os.environ["PATH"] = old


def _build_key() -> str:
    """What a build depends on: the sources, the flags, torch and the compiler."""
    parts = [(CSRC / s).read_bytes() for s in SOURCES + HEADERS]
    parts += [" ".join(CFLAGS).encode(), torch.__version__.encode(),
              str(_compiler()).encode()]
    return hashlib.sha256(b"\0".join(parts)).hexdigest()


@contextlib.contextmanager
def _exclusive(path: Path):
    """An exclusive lock on ``path`` across processes, released when this process ends
    (flock), unlike cpp_extension's own lock file, which a build killed midway leaves
    behind for every later process to wait on."""
    with open(path, "a") as f:
        if fcntl is not None:
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(f, fcntl.LOCK_UN)


def _build() -> Path:
    """The operators' shared library in `build_directory`: the build there when its key
    (`_build_key`) matches, else compiled now (one process at a time; cpp_extension
    recompiles only what changed). Raises RuntimeError / OSError."""
    out = build_directory()
    out.mkdir(parents=True, exist_ok=True)
    lib, stamp, key = out / f"{NAME}.so", out / f"{NAME}.key", _build_key()

    def current() -> bool:
        return lib.is_file() and stamp.is_file() and stamp.read_text() == key

    if current():
        return lib
    from torch.utils import cpp_extension

    with _exclusive(out / f"{NAME}.flock"):
        if current():  # another process built it while this one waited
            return lib
        (out / "lock").unlink(missing_ok=True)  # cpp_extension's, left by a killed build
        with _ninja_on_path():
            if not cpp_extension.is_ninja_available():
                raise RuntimeError("ninja not found (pip install ninja)")
            path = cpp_extension.load(name=NAME, sources=[str(CSRC / s) for s in SOURCES],
                                      extra_cflags=list(CFLAGS), build_directory=str(out),
                                      is_python_module=False, verbose=False)
        tmp = stamp.with_suffix(".key.tmp")
        tmp.write_text(key)
        os.replace(tmp, stamp)
    return Path(path)


def _register_python_parts() -> None:
    """The ops' fake kernels (shapes and dtypes only) and the loss's autograd formula
    (once per process: a second load of the library registers nothing new)."""
    global _registered
    if _registered:
        return
    _registered = True
    lib = torch.library

    @lib.register_fake("unibtf::gemm")
    def _(a, b, bias=None, relu=False, threads=1):
        return a.new_empty((a.shape[0], b.shape[1]))

    @lib.register_fake("unibtf::gemm_into")
    def _(out, a, b, bias=None, relu=False, accumulate=False, threads=1):
        return None

    @lib.register_fake("unibtf::decode")
    def _(latents, light_s, view_s, weights_t, biases, in_features, outputs, chunk=512,
          threads=1):
        return latents.new_empty((latents.shape[0], outputs))

    @lib.register_fake("unibtf::decode_basis")
    def _(latents, light_s, view_s, weights_t, biases, in_features, coef_weights_t,
          coef_biases, coef_in_features, basis_size, chunk=256, threads=1):
        return latents.new_empty((latents.shape[0], 3))

    @lib.register_fake("unibtf::decode_basis_features")
    def _(latents, features, weights_t, biases, in_features, coef_weights_t, coef_biases,
          coef_in_features, basis_size, chunk=256, threads=1):
        return latents.new_empty((latents.shape[0], 3))

    @lib.register_fake("unibtf::decoder_loss")
    def _(latents, light_s, view_s, targets, weights, biases, normaliser, loss, chunk, threads):
        return (latents.new_empty(()), latents.new_empty(latents.shape),
                [w.new_empty(w.shape) for w in weights], [b.new_empty(b.shape) for b in biases])

    def setup_context(ctx, inputs, output):
        _, g_latents, g_weights, g_biases = output
        ctx.layers = len(g_weights)
        ctx.save_for_backward(g_latents, *g_weights, *g_biases)

    def backward(ctx, grad_loss, *_):
        g_latents, *rest = ctx.saved_tensors
        n = ctx.layers
        return (g_latents * grad_loss, None, None, None, [g * grad_loss for g in rest[:n]],
                [g * grad_loss for g in rest[n:]], None, None, None, None)

    lib.register_autograd("unibtf::decoder_loss", backward, setup_context=setup_context)


@dataclass
class DecoderKernelWeights:
    """A decoder's layers as `NativeKernels.decode` reads them: per layer W^T [K', NP]
    (NP = the output width padded to a multiple of the vector width, K' >= the real
    input width ``kin``) and the bias [NP]."""

    latent_size: int
    outputs: int
    weights_t: list[torch.Tensor]
    biases: list[torch.Tensor]
    kin: list[int]

    @classmethod
    def from_layers(cls, layers: list[tuple[torch.Tensor, torch.Tensor, int]],
                    latent_size: int, outputs: int,
                    vector_width: int | None = None) -> "DecoderKernelWeights":
        """``layers``: per layer (W^T [K', NP] fp32, bias [NP], real K). With
        ``vector_width``, the last layer's columns are cut to the fewest whole vectors
        that hold ``outputs`` (its extra columns are zeros: less work, same values)."""
        wts = [wt for wt, _, _ in layers]
        biases = [b for _, b, _ in layers]
        if vector_width:
            keep = -(-outputs // vector_width) * vector_width
            if keep < wts[-1].shape[1]:
                wts[-1] = wts[-1][:, :keep].contiguous()
                biases[-1] = biases[-1][:keep].contiguous()
        return cls(latent_size, outputs, wts, biases, [int(k) for _, _, k in layers])


@dataclass
class BasisKernelWeights:
    """A basis decoder as `NativeKernels.decode_basis` (``kin[0]`` = 4: s(light), s(view))
    or `NativeKernels.decode_basis_features` (``kin[0]`` = F, the width of its feature
    rows) reads it: the basis MLP's layers
    (W^T [K', NP], bias [NP], real input width; the last layer's NP = vector width + 3 x
    (``basis_size`` rounded up to the vector width), laid out as the kernel reads it,
    csrc/kernels.h) and the coefficient MLP's (none: c = z), each NP a multiple of the
    vector width it was built for."""

    latent_size: int
    basis_size: int
    vector_width: int
    weights_t: list[torch.Tensor]
    biases: list[torch.Tensor]
    kin: list[int]
    coef_weights_t: list[torch.Tensor]
    coef_biases: list[torch.Tensor]
    coef_kin: list[int]


class NativeKernels:
    """The loaded operators' calls on fp32 CPU tensors. ``threads`` > 1 splits a call's
    rows over that many of torch's intra-op threads."""

    openmp = True  # the calls split their own rows over torch's intra-op threads

    def __init__(self, path: Path):
        self.path = path
        self._ops = torch.ops.unibtf

    @property
    def isa(self) -> str:
        """The instruction-set variant the calls run (``generic``, ``avx2``, ``avx512``)."""
        return str(self._ops.selected_isa())

    @property
    def vector_width(self) -> int:
        """Floats per vector of the running variant (4, 8 or 16): padded widths must be
        a multiple of it."""
        return int(self._ops.vector_width())

    def variants(self) -> dict[str, bool]:
        """Every compiled variant and whether this CPU runs it."""
        return {v: bool(self._ops.cpu_supports(v)) for v in self._ops.isa_variants()}

    @staticmethod
    def _rows(t: torch.Tensor, name: str) -> torch.Tensor:
        if t.dtype != torch.float32 or t.device.type != "cpu" or t.ndim != 2:
            raise ValueError(f"{name}: expected a 2-D float32 CPU tensor, got "
                             f"{tuple(t.shape)} {t.dtype} on {t.device}")
        return t

    @staticmethod
    def _into(out: torch.Tensor | None, res: torch.Tensor) -> torch.Tensor:
        """An op's result, or copied into the caller's ``out``."""
        if out is None:
            return res
        with torch.inference_mode(out.is_inference()):  # a Python thread has no mode of its own
            return out.copy_(res)

    def _check_lanes(self, weights: BasisKernelWeights, op: str) -> None:
        """Refuse basis weights laid out for another vector width than these kernels'."""
        if weights.vector_width != self.vector_width:
            raise ValueError(f"{op}: weights laid out for {weights.vector_width}-lane "
                             f"vectors; the {self.isa} kernels run {self.vector_width}")

    def decode(self, weights: DecoderKernelWeights, latents: torch.Tensor,
               light_s: torch.Tensor, view_s: torch.Tensor, out: torch.Tensor | None = None,
               chunk: int = 512, threads: int = 1) -> torch.Tensor:
        """The decoder on latents [N, k], light_s / view_s [N, 2] -> [N, outputs]
        (copied into ``out`` where given), ``chunk`` rows at a time in each thread."""
        z, ls, vs = (self._rows(t, n) for t, n in ((latents, "latents"), (light_s, "light_s"),
                                                    (view_s, "view_s")))
        n = z.shape[0]
        if z.shape[1] != weights.latent_size or ls.shape != (n, 2) or vs.shape != (n, 2) \
                or (out is not None and out.shape != (n, weights.outputs)):
            raise ValueError(f"decode: shapes {tuple(z.shape)}, {tuple(ls.shape)}, "
                             f"{tuple(vs.shape)} -> {None if out is None else tuple(out.shape)} "
                             f"do not match a k = {weights.latent_size} decoder")
        res = self._ops.decode(z, ls, vs, weights.weights_t, weights.biases, weights.kin,
                               weights.outputs, int(chunk), int(threads))
        return self._into(out, res)

    def decode_basis(self, weights: BasisKernelWeights, latents: torch.Tensor,
                     light_s: torch.Tensor, view_s: torch.Tensor,
                     out: torch.Tensor | None = None, chunk: int = 256,
                     threads: int = 1) -> torch.Tensor:
        """The basis decoder on latents [N, k], light_s / view_s [N, 2] -> RGB [N, 3]
        (copied into ``out`` where given), ``chunk`` rows at a time in each thread."""
        z, ls, vs = (self._rows(t, n) for t, n in ((latents, "latents"), (light_s, "light_s"),
                                                    (view_s, "view_s")))
        n = z.shape[0]
        if z.shape[1] != weights.latent_size or ls.shape != (n, 2) or vs.shape != (n, 2) \
                or (out is not None and out.shape != (n, 3)):
            raise ValueError(f"decode_basis: shapes {tuple(z.shape)}, {tuple(ls.shape)}, "
                             f"{tuple(vs.shape)} -> {None if out is None else tuple(out.shape)} "
                             f"do not match a k = {weights.latent_size} basis decoder")
        self._check_lanes(weights, "decode_basis")
        res = self._ops.decode_basis(z, ls, vs, weights.weights_t, weights.biases, weights.kin,
                                     weights.coef_weights_t, weights.coef_biases,
                                     weights.coef_kin, weights.basis_size, int(chunk),
                                     int(threads))
        return self._into(out, res)

    def decode_basis_features(self, weights: BasisKernelWeights, latents: torch.Tensor,
                              features: torch.Tensor, out: torch.Tensor | None = None,
                              chunk: int = 256, threads: int = 1) -> torch.Tensor:
        """The basis decoder on latents [N, k] and its direction features [N, F] (the
        first layer's inputs, ``F = weights.kin[0]``: `direction_features` of any
        encoding) -> RGB [N, 3] (copied into ``out`` where given), ``chunk`` rows at a
        time in each thread."""
        z, x = self._rows(latents, "latents"), self._rows(features, "features")
        n = z.shape[0]
        if z.shape[1] != weights.latent_size or x.shape != (n, weights.kin[0]) \
                or (out is not None and out.shape != (n, 3)):
            raise ValueError(f"decode_basis_features: shapes {tuple(z.shape)}, "
                             f"{tuple(x.shape)} -> {None if out is None else tuple(out.shape)} "
                             f"do not match a k = {weights.latent_size} basis decoder of "
                             f"{weights.kin[0]} direction inputs")
        self._check_lanes(weights, "decode_basis_features")
        res = self._ops.decode_basis_features(z, x, weights.weights_t, weights.biases,
                                              weights.kin, weights.coef_weights_t,
                                              weights.coef_biases, weights.coef_kin,
                                              weights.basis_size, int(chunk), int(threads))
        return self._into(out, res)

    def decoder_loss(self, latents: torch.Tensor, light_s: torch.Tensor, view_s: torch.Tensor,
                     targets: torch.Tensor, weights: list[torch.Tensor],
                     biases: list[torch.Tensor], normaliser: float, loss: str = "l1",
                     chunk: int = 256, threads: int = 1) -> torch.Tensor:
        """``sum |pred - target| / normaliser`` (``loss="l2"``: of the squares) of the
        stereographic decoder with nn.Linear ``weights`` [out, in] and ``biases`` on
        latents [B, k] x L pairs (light_s, view_s [B, L, 2], targets [B, L, c]),
        differentiable in the latents, weights and biases; ``threads`` parts of the ABRDFs
        with their own gradient sums, added in a fixed order."""
        return self._ops.decoder_loss(latents, light_s, view_s, targets, list(weights),
                                      list(biases), float(normaliser), loss, int(chunk),
                                      int(threads))[0]

    def gemm(self, a: torch.Tensor, b: torch.Tensor, out: torch.Tensor,
             bias: torch.Tensor | None = None, relu: bool = False, accumulate: bool = False,
             threads: int = 1) -> torch.Tensor:
        """``out (+)= act(a @ b + bias)`` for a [M, K] (any strides: a transposed view
        reads as A^T), b [K, N] and out [M, N] with unit column strides, N a multiple of
        `vector_width`, bias [N] contiguous or None; the M rows split over ``threads``.
        Returns ``out``."""
        self._ops.gemm_into(out, a, b, bias, bool(relu), bool(accumulate), int(threads))
        return out

    def fma_peak(self, iterations: int, threads: int = 1) -> float:
        """Run ``iterations`` x 24 x `vector_width` register-only FMAs in each of
        ``threads`` threads at once (the peak-rate loop); returns a checksum."""
        return float(self._ops.fma_peak(int(iterations), int(threads)))

    def fma_peak_flops_per_iteration(self) -> float:
        """FLOPs of one iteration of the FMA peak loop (24 chains of vector FMAs)."""
        return 2.0 * 24 * self.vector_width


def native_kernels() -> NativeKernels | None:
    """The native kernels, built on first use; None where they are unavailable. Raises
    UnibtfError where ``UNIBTF_NATIVE_ISA`` names a variant this CPU cannot run."""
    if "kernels" not in _state:
        with _lock:
            if "kernels" not in _state:
                _state["kernels"], _state["reason"], _state["error"] = _load()
    if _state.get("error"):
        raise UnibtfError(_state["error"])
    return _state["kernels"]


def native_unavailable_reason() -> str | None:
    """Why `native_kernels()` is None (None when they loaded)."""
    try:
        native_kernels()
    except UnibtfError as e:
        return str(e)
    return _state.get("reason")


def select_isa(isa: str) -> str:
    """Run the kernels' ``isa`` variant from now on in this process; returns the one that
    ran before. UnibtfError where it is not compiled or this CPU cannot run it."""
    k = native_kernels()
    if k is None:
        raise UnibtfError(f"native kernels unavailable: {native_unavailable_reason()}")
    variants = k.variants()
    if isa not in variants:
        raise UnibtfError(f"no native kernel variant {isa!r}; choose one of {sorted(variants)}")
    if not variants[isa]:
        runs = [v for v, ok in variants.items() if ok]
        raise UnibtfError(f"this CPU cannot run the {isa} native kernels; it runs {runs}")
    before = k.isa
    torch.ops.unibtf.select_isa(isa)
    return before


def _load() -> tuple[NativeKernels | None, str | None, str | None]:
    """(kernels, why unavailable, the error to raise)."""
    if os.environ.get("UNIBTF_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None, "disabled by UNIBTF_NATIVE", None
    if _compiler() is None:
        return None, "no C++ compiler found (set CXX, or install g++)", None
    try:
        path = _build()
        torch.ops.load_library(str(path))
        _register_python_parts()
    except (OSError, RuntimeError, ImportError, subprocess.SubprocessError) as e:
        first = str(e).strip().splitlines()
        why = first[0] if first else type(e).__name__
        return None, f"the native kernels did not build: {why}", None
    kernels = NativeKernels(path)
    forced = os.environ.get(ISA_ENV, "").strip().lower()
    if forced:
        variants = kernels.variants()
        if forced not in variants:
            return None, None, (f"{ISA_ENV}={forced}: no such native kernel variant; choose "
                                f"one of {sorted(variants)}")
        if not variants[forced]:
            runs = [v for v, ok in variants.items() if ok]
            return None, None, (f"{ISA_ENV}={forced}: this CPU cannot run the {forced} "
                                f"kernels; it runs {runs} (unset {ISA_ENV} to take the best)")
        torch.ops.unibtf.select_isa(forced)
    return kernels, None, None


def describe() -> str:
    """One line on the native kernels: which variant runs, where they were built, or
    why not."""
    try:
        k = native_kernels()
    except UnibtfError as e:
        return f"native kernels refused: {e}"
    if k is None:
        return f"native kernels unavailable ({native_unavailable_reason()}): torch paths in use"
    variants = k.variants()
    other = ", ".join(f"{v} {'runs' if ok else 'unavailable on this CPU'}"
                      for v, ok in variants.items() if v != k.isa)
    return (f"native kernels: {k.isa} variant ({k.vector_width}-lane vectors; {other}), "
            f"torch operators unibtf::*, built in {k.path.parent}")
