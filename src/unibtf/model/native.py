"""Native CPU kernels: building, caching, loading and calling `native_mlp.c`.

Owns the optional C side of the model's hot paths: compiling the source once per
machine with the system C compiler (``-O3 -march=native``) into a cache directory,
loading it through ctypes, and the typed calls the model's hot paths use: the decoder
(`NativeKernels.decode`), its training loss (`NativeKernels.decoder_l1_train`), and a
threaded GEMM with bias and ReLU fused (`NativeKernels.gemm`: the angular MLP,
`unibtf.model.dense_mlp`, and the encoder's pooling), plus the FMA peak loop for the
benchmarks.

Threads: built with OpenMP (``-fopenmp``), a call splits its rows over ``threads``
threads of the process's OpenMP runtime. The library links ``libgomp.so.1`` by soname,
and torch has loaded its own copy under that soname before this library loads, so the
two share one runtime: the threads are torch's intra-op workers, which are still
spinning after torch's last parallel region. (Two pools would fight over the cores:
Python threads running the C code measured 28 ms per decoder training pass right after
a torch GEMM against 21 ms alone, n = 64 x 256, 2 threads.) Without OpenMP
(`NativeKernels.openmp` False) callers split rows over Python threads instead (ctypes
releases the GIL during a call).

Everything here is optional. Without a C compiler, where the build fails, or with
``UNIBTF_NATIVE=0`` in the environment, `native_kernels()` returns None and callers keep
their torch path; `native_unavailable_reason()` says why. ``UNIBTF_CACHE_DIR`` moves the
cache (default ``~/.cache/unibtf``); ``CC`` picks the compiler; ``UNIBTF_NATIVE_CFLAGS``
adds compiler flags.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import torch

__all__ = ["NativeKernels", "DecoderKernelWeights", "native_kernels",
           "native_unavailable_reason", "describe"]

SOURCE = Path(__file__).with_name("native_mlp.c")
FLAGS = ("-O3", "-std=gnu11", "-fPIC", "-shared")
ARCH_FLAGS = ("-march=native",)
OPENMP_FLAGS = ("-fopenmp",)

_lock = threading.Lock()
_state: dict = {}  # "kernels": NativeKernels | None, "reason": str | None

_P = ctypes.c_void_p
_I = ctypes.c_int
_L = ctypes.c_int64


def _cache_dir() -> Path:
    base = os.environ.get("UNIBTF_CACHE_DIR")
    if base:
        return Path(base)
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return home / "unibtf"


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or (cc if Path(cc).is_file() else None)
    return shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def _cpu_signature() -> str:
    """What -march=native depends on: the architecture and the CPU's feature flags."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return platform.machine() + ":" + line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine() + ":" + platform.processor()


def _extra_flags() -> tuple[str, ...]:
    """``UNIBTF_NATIVE_CFLAGS``: compiler flags added after the defaults (e.g.
    ``-mno-avx512f`` for the AVX2 kernels, or ``-march=x86-64-v3`` for a portable build)."""
    return tuple(os.environ.get("UNIBTF_NATIVE_CFLAGS", "").split())


def _build(cc: str) -> Path:
    """Compile `SOURCE` for this machine into the cache (atomic rename); reuse a
    previous build with the same source, compiler, flags and CPU. Raises RuntimeError."""
    version = subprocess.run([cc, "--version"], capture_output=True, text=True,
                             timeout=30).stdout
    extra_flags = _extra_flags()
    key = hashlib.sha256(b"\0".join([
        SOURCE.read_bytes(), version.encode(),
        " ".join(FLAGS + ARCH_FLAGS + OPENMP_FLAGS + extra_flags).encode(),
        _cpu_signature().encode()])).hexdigest()[:16]
    cache = _cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        cache = Path(tempfile.gettempdir()) / f"unibtf-{os.getuid()}"
        cache.mkdir(parents=True, exist_ok=True)
    lib = cache / f"native_mlp-{key}.so"
    if lib.is_file():
        return lib
    errors = []
    # -march=native is not known to every compiler, nor -fopenmp to every toolchain
    for extra in (OPENMP_FLAGS + ARCH_FLAGS, ARCH_FLAGS, OPENMP_FLAGS, ()):
        fd, tmp = tempfile.mkstemp(prefix=lib.name + ".", suffix=".tmp", dir=cache)
        os.close(fd)
        try:
            r = subprocess.run([cc, *FLAGS, *extra, *extra_flags, "-o", tmp, str(SOURCE)],
                               capture_output=True, text=True, timeout=120)
            if r.returncode == 0:
                os.replace(tmp, lib)
                return lib
            errors.append(r.stderr.strip().splitlines()[:3])
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    raise RuntimeError(f"{cc} could not compile {SOURCE.name}: {errors}")


@dataclass
class DecoderKernelWeights:
    """A decoder's layers as `NativeKernels.decode` reads them: per layer W^T [K', NP]
    (NP = output width padded to a multiple of 16, K' >= the real input width) and the
    bias [NP], with the real input widths ``kin`` and the ctypes arrays of pointers. The
    tensors are kept here so that the pointers stay valid."""

    latent_size: int
    outputs: int
    tensors: list[torch.Tensor]
    kin: ctypes.Array
    np: ctypes.Array
    wt: ctypes.Array
    ldw: ctypes.Array
    bias: ctypes.Array

    @classmethod
    def from_layers(cls, layers: list[tuple[torch.Tensor, torch.Tensor, int]],
                    latent_size: int, outputs: int) -> "DecoderKernelWeights":
        """``layers``: per layer (W^T [K', NP] fp32 contiguous, bias [NP], real K)."""
        tensors = [t for wt, b, _ in layers for t in (wt, b)]
        n = len(layers)
        return cls(latent_size, outputs, tensors,
                   kin=(_I * n)(*[k for _, _, k in layers]),
                   np=(_I * n)(*[wt.shape[1] for wt, _, _ in layers]),
                   wt=(_P * n)(*[wt.data_ptr() for wt, _, _ in layers]),
                   ldw=(_L * n)(*[wt.stride(0) for wt, _, _ in layers]),
                   bias=(_P * n)(*[b.data_ptr() for _, b, _ in layers]))


class NativeKernels:
    """The loaded library's calls on fp32 CPU tensors, with the GIL released. ``threads``
    > 1 splits a call's rows over that many OpenMP threads where `openmp` is True (else
    the call runs in the calling thread)."""

    def __init__(self, path: Path):
        lib = ctypes.CDLL(str(path))
        lib.unibtf_vector_width.restype = _I
        lib.unibtf_openmp.restype = _I
        lib.unibtf_decode.argtypes = [_L, _I, _P, _L, _P, _L, _P, _L, _I, _P, _P, _P, _P,
                                      _P, _P, _L, _I, _L, _I]
        lib.unibtf_decode.restype = _I
        lib.unibtf_decoder_l1_train.argtypes = [_L, _L, _I, _P, _P, _P, _P, _I, _P, _P, _P,
                                                _P, _P, _P, _P, _P, _L, _I, _I, _P, _P, _P,
                                                _L, _I, ctypes.POINTER(_I)]
        lib.unibtf_decoder_l1_train.restype = ctypes.c_double
        lib.unibtf_gemm.argtypes = [_P, _L, _L, _L, _I, _P, _L, _I, _P, _P, _L, _I, _I, _I]
        lib.unibtf_gemm.restype = None
        lib.unibtf_fma_peak.argtypes = [_L, _I]
        lib.unibtf_fma_peak.restype = ctypes.c_double
        self._lib = lib
        self.path = path
        self.vector_width = int(lib.unibtf_vector_width())
        self.openmp = bool(lib.unibtf_openmp())

    @staticmethod
    def _rows(t: torch.Tensor, name: str) -> torch.Tensor:
        if t.dtype != torch.float32 or t.device.type != "cpu" or t.ndim != 2:
            raise ValueError(f"{name}: expected a 2-D float32 CPU tensor, got "
                             f"{tuple(t.shape)} {t.dtype} on {t.device}")
        return t if t.stride(1) == 1 else t.contiguous()

    def decode(self, weights: DecoderKernelWeights, latents: torch.Tensor,
               light_s: torch.Tensor, view_s: torch.Tensor, out: torch.Tensor,
               chunk: int, threads: int = 1) -> None:
        """The decoder on latents [N, k], light_s / view_s [N, 2] into out [N, outputs]
        (row-major, unit column stride), ``chunk`` rows at a time in each thread."""
        z, ls, vs = (self._rows(t, n) for t, n in ((latents, "latents"), (light_s, "light_s"),
                                                    (view_s, "view_s")))
        n = z.shape[0]
        if z.shape[1] != weights.latent_size or ls.shape != (n, 2) or vs.shape != (n, 2) \
                or out.shape != (n, weights.outputs) or out.stride(1) != 1:
            raise ValueError(f"decode: shapes {tuple(z.shape)}, {tuple(ls.shape)}, "
                             f"{tuple(vs.shape)} -> {tuple(out.shape)} do not match a "
                             f"k = {weights.latent_size} decoder")
        if n == 0:
            return
        rc = self._lib.unibtf_decode(
            n, weights.latent_size, z.data_ptr(), z.stride(0), ls.data_ptr(), ls.stride(0),
            vs.data_ptr(), vs.stride(0), len(weights.kin), weights.kin, weights.np,
            weights.wt, weights.ldw, weights.bias, out.data_ptr(), out.stride(0),
            weights.outputs, int(chunk), int(threads))
        if rc != 0:
            raise MemoryError(f"native decode of {n} rows: out of memory")

    def decoder_l1_train(self, layers: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]],
                         w1z: torch.Tensor, latents: torch.Tensor, light_s: torch.Tensor,
                         view_s: torch.Tensor, targets: torch.Tensor,
                         grads: list[tuple[torch.Tensor, torch.Tensor]],
                         g_latents: torch.Tensor, chunk: int, threads: int = 1) -> float:
        """The decoder's L1 loss on latents [B, k] x L pairs (light_s, view_s [B, L, 2],
        targets [B, L, c]) and its gradient, in one pass in this thread; returns
        ``sum |pred - target|`` and *adds* the gradients into ``grads`` and ``g_latents``.
        ``threads`` > 1 splits the ABRDFs into as many parts with their own sums, added in
        a fixed order.

        ``layers``: per layer (W^T [K', NP] forward, bias [NP], W [rows, NP_prev] for the
        backward (unused for layer 0), real input width); ``w1z``: layer 0's latent columns
        [rows, kpad]; ``grads``: per layer (dW^T [K', NP], db [NP]) contiguous, zeroed by
        the caller or holding earlier sums."""
        b, l = targets.shape[:2]
        k = latents.shape[1]
        tensors = [latents, light_s, view_s, targets, w1z, g_latents] + \
            [t for wt, bias, w, _ in layers for t in (wt, bias, w)] + \
            [t for pair in grads for t in pair]
        if any(t.dtype != torch.float32 or t.device.type != "cpu" or not t.is_contiguous()
               for t in tensors):
            raise ValueError("decoder_l1_train: every tensor must be contiguous float32 on the CPU")
        if light_s.shape != (b, l, 2) or view_s.shape != (b, l, 2) or latents.shape[0] != b \
                or g_latents.shape != latents.shape or len(grads) != len(layers):
            raise ValueError(f"decoder_l1_train: shapes latents {tuple(latents.shape)}, "
                             f"light_s {tuple(light_s.shape)}, targets {tuple(targets.shape)} "
                             f"do not match")
        if w1z.shape[1] % self.vector_width or w1z.shape[1] < k:
            raise ValueError(f"decoder_l1_train: w1z {tuple(w1z.shape)} must have a multiple of "
                             f"{self.vector_width} columns, at least k = {k}")
        for (wt, bias, _, _), (dw, db) in zip(layers, grads):
            if dw.shape != wt.shape or db.shape != bias.shape or wt.stride(0) != wt.shape[1]:
                raise ValueError("decoder_l1_train: gradient buffers must match the layers")
        n = len(layers)
        status = _I(0)
        loss = self._lib.unibtf_decoder_l1_train(
            b, l, k, latents.data_ptr(), light_s.data_ptr(), view_s.data_ptr(),
            targets.data_ptr(), n, (_I * n)(*[kin for *_, kin in layers]),
            (_I * n)(*[wt.shape[1] for wt, *_ in layers]),
            (_P * n)(*[wt.data_ptr() for wt, *_ in layers]),
            (_L * n)(*[wt.stride(0) for wt, *_ in layers]),
            (_P * n)(*[bias.data_ptr() for _, bias, _, _ in layers]),
            (_P * n)(*[w.data_ptr() for _, _, w, _ in layers]),
            (_L * n)(*[w.stride(0) for _, _, w, _ in layers]),
            w1z.data_ptr(), w1z.stride(0), w1z.shape[1], targets.shape[2],
            (_P * n)(*[dw.data_ptr() for dw, _ in grads]),
            (_P * n)(*[db.data_ptr() for _, db in grads]),
            g_latents.data_ptr(), int(chunk), int(threads), ctypes.byref(status))
        if status.value != 0:
            raise MemoryError(f"native decoder training pass on {b} x {l} rows: out of memory")
        return float(loss)

    def gemm(self, a: torch.Tensor, b: torch.Tensor, out: torch.Tensor,
             bias: torch.Tensor | None = None, relu: bool = False, accumulate: bool = False,
             threads: int = 1) -> torch.Tensor:
        """``out (+)= act(a @ b + bias)`` for a [M, K] (any strides: a transposed view
        reads as A^T), b [K, N] and out [M, N] with unit column strides, N a multiple of
        `vector_width`, bias [N] contiguous or None; the M rows split over ``threads``.
        Returns ``out``."""
        m, k = a.shape
        if b.shape[0] != k or out.shape != (m, b.shape[1]) or b.shape[1] % self.vector_width \
                or b.stride(1) != 1 or out.stride(1) != 1 \
                or (bias is not None and (bias.shape != (b.shape[1],)
                                          or not bias.is_contiguous())) \
                or any(t.dtype != torch.float32 or t.device.type != "cpu"
                       for t in (a, b, out) + (() if bias is None else (bias,))):
            raise ValueError(f"gemm: a {tuple(a.shape)}, b {tuple(b.shape)}, out "
                             f"{tuple(out.shape)}: float32 CPU, unit column strides, widths "
                             f"multiples of {self.vector_width}")
        self._lib.unibtf_gemm(a.data_ptr(), a.stride(0), a.stride(1), m, k, b.data_ptr(),
                              b.stride(0), b.shape[1],
                              None if bias is None else bias.data_ptr(), out.data_ptr(),
                              out.stride(0), int(relu), int(accumulate), int(threads))
        return out

    def fma_peak(self, iterations: int, threads: int = 1) -> float:
        """Run ``iterations`` x 24 x `vector_width` register-only FMAs in each of
        ``threads`` threads at once (the peak-rate loop); returns a checksum."""
        return float(self._lib.unibtf_fma_peak(int(iterations), int(threads)))

    def fma_peak_flops_per_iteration(self) -> float:
        return 2.0 * 24 * self.vector_width


def native_kernels() -> NativeKernels | None:
    """The native kernels, built on first use; None where they are unavailable."""
    if "kernels" in _state:
        return _state["kernels"]
    with _lock:
        if "kernels" not in _state:
            _state["kernels"], _state["reason"] = _load()
    return _state["kernels"]


def native_unavailable_reason() -> str | None:
    """Why `native_kernels()` is None (None when they loaded)."""
    native_kernels()
    return _state.get("reason")


def _load() -> tuple[NativeKernels | None, str | None]:
    if os.environ.get("UNIBTF_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None, "disabled by UNIBTF_NATIVE"
    cc = _compiler()
    if cc is None:
        return None, "no C compiler found (set CC, or install gcc)"
    try:
        return NativeKernels(_build(cc)), None
    except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as e:
        return None, str(e)


def describe() -> str:
    """One line on the native kernels: where they were built and how, or why not."""
    k = native_kernels()
    if k is None:
        return f"native kernels unavailable ({native_unavailable_reason()}): torch paths in use"
    return (f"native kernels: {k.path} ({k.vector_width}-lane vectors, "
            f"{'OpenMP threads' if k.openmp else 'Python threads'})")
