"""The native kernels: their GEMM equals torch's at every tile shape, every compiled
instruction-set variant this CPU runs decodes and trains like the reference (and the
others are reported unavailable), a forced variant the CPU lacks is refused, and without
a compiler the package reports why and keeps working."""

import os
import subprocess
import sys

import pytest
import torch

import unibtf.model.native as native_module
from unibtf.errors import UnibtfError


@pytest.fixture
def kernels(native_kernels):
    return native_kernels


@pytest.mark.parametrize("rows", [1, 5, 6, 7, 13, 100])
@pytest.mark.parametrize("k,np_", [(1, 16), (36, 112), (106, 112), (20, 48), (64, 128)])
@pytest.mark.parametrize("relu", [False, True])
def test_gemm_equals_torch_at_every_tile_shape(kernels, rows, k, np_, relu):
    g = torch.Generator().manual_seed(rows * 1000 + k)
    x = torch.randn(rows, k + 3, generator=g)  # wider than k: only k columns are read
    wt = torch.randn(k + 5, np_, generator=g)
    b = torch.randn(np_, generator=g)
    out = kernels.gemm(x[:, :k], wt[:k], torch.empty(rows, np_), bias=b, relu=relu)
    ref = x[:, :k] @ wt[:k] + b
    if relu:
        ref = ref.relu()
    assert out.shape == (rows, np_)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    if relu:
        assert (out == 0).any() and (out > 0).any()


def test_gemm_rejects_widths_off_the_vector_width(kernels):
    with pytest.raises(ValueError, match="multiples of"):
        kernels.gemm(torch.randn(4, 8), torch.randn(8, kernels.vector_width + 1),
                     torch.empty(4, kernels.vector_width + 1),
                     bias=torch.zeros(kernels.vector_width + 1))


def test_decode_rejects_mismatched_shapes(kernels):
    from unibtf.model import UniversalCodec, model_preset

    dec = UniversalCodec(model_preset("cpu", 8)).eval().decoder
    weights = dec._native_weights()
    z, lv, out = torch.randn(10, 16), torch.randn(10, 2), torch.empty(10, 3)
    with pytest.raises(ValueError, match="k = 8 decoder"):
        kernels.decode(weights, z, lv, lv, out, 64)
    with pytest.raises(ValueError, match="float32 CPU"):
        kernels.decode(weights, z[:, :8].double(), lv, lv, out, 64)
    with pytest.raises(ValueError, match="k = 8 decoder"):  # the operator checks too
        torch.ops.unibtf.decode(z, lv, lv, weights.weights_t, weights.biases, weights.kin,
                                3, 64, 1)


@pytest.mark.parametrize("env,reason", [({"CXX": "/nonexistent/c++"}, "no C++ compiler"),
                                        ({"UNIBTF_NATIVE": "0"}, "disabled by UNIBTF_NATIVE")])
def test_without_native_kernels_the_decoder_still_decodes(tmp_path, env, reason):
    script = (
        "import torch\n"
        "from unibtf.model import UniversalCodec, model_preset\n"
        "from unibtf.model.native import native_kernels, native_unavailable_reason\n"
        "c = UniversalCodec(model_preset('cpu', 32)).eval()\n"
        "z, l = torch.randn(3000, 32), torch.rand(3000, 2)\n"
        "with torch.inference_mode():\n"
        "    d = (c.decode_preprocessed(z, l, l) - c.decoder._forward_reference(z, l, l))\n"
        "print(native_kernels() is None, native_unavailable_reason(), float(d.abs().max()))\n")
    run_env = {**os.environ, "UNIBTF_CACHE_DIR": str(tmp_path), **env}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       env=run_env, timeout=120)
    assert r.returncode == 0, r.stderr
    none, rest = r.stdout.strip().split(" ", 1)
    assert none == "True" and reason in rest
    assert float(rest.rsplit(" ", 1)[1]) < 1e-5
    assert not list(tmp_path.rglob("*.so"))


def test_fma_peak_loop_runs(kernels):
    assert kernels.vector_width in (4, 8, 16)
    assert kernels.fma_peak_flops_per_iteration() == 48 * kernels.vector_width
    one = kernels.fma_peak(1000)
    assert one == pytest.approx(kernels.fma_peak(1000))
    assert kernels.fma_peak(1000, threads=2) == pytest.approx(2 * one)  # one sum per thread


@pytest.mark.parametrize("m,k,n,threads", [(7, 700, 48, 2), (130, 257, 32, 3), (1, 5, 16, 2)])
def test_gemm_transposed_long_inner_accumulating(kernels, m, k, n, threads):
    g = torch.Generator().manual_seed(m + k)
    a_t = torch.randn(k, m, generator=g)  # read as a = a_t^T (strides (1, m))
    b = torch.randn(k, n, generator=g)
    bias = torch.randn(n, generator=g)
    out = torch.randn(m, n, generator=g)
    start = out.clone()
    kernels.gemm(a_t.T, b, out, accumulate=True, threads=threads)  # K > 256: blocked
    torch.testing.assert_close(out, start + a_t.T @ b, rtol=1e-5, atol=1e-4)
    kernels.gemm(a_t.T, b, out, bias=bias, relu=True, threads=threads)
    torch.testing.assert_close(out, (a_t.T @ b + bias).relu(), rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError, match="multiples of"):
        kernels.gemm(a_t.T, b[:, :n - 1], out[:, :n - 1].contiguous())


@pytest.mark.skipif(__import__("platform").machine() != "x86_64", reason="x86 variants")
def test_every_variant_is_compiled_and_the_best_one_runs(kernels):
    variants = kernels.variants()
    assert list(variants) == ["generic", "avx2", "avx512"]
    assert variants["generic"]
    flags = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
    assert variants["avx2"] == (" avx2" in flags and " fma" in flags)
    assert variants["avx512"] == (" avx512f" in flags)
    best = "avx512" if variants["avx512"] else "avx2" if variants["avx2"] else "generic"
    if not os.environ.get(native_module.ISA_ENV):
        assert kernels.isa == best
    assert kernels.isa in native_module.describe()
    for name, runs in variants.items():
        if not runs:
            assert f"{name} unavailable on this CPU" in native_module.describe()
            with pytest.raises(UnibtfError, match=f"cannot run the {name}"):
                native_module.select_isa(name)
    with pytest.raises(UnibtfError, match="no native kernel variant 'sse9'"):
        native_module.select_isa("sse9")


def test_each_variant_decodes_and_trains_like_the_reference(variant, kernels):
    """The decoder's inference (NaN rows included), its training pass (L1 and squared)
    and a GEMM, on every variant this CPU runs."""
    from unibtf.model import UniversalCodec, model_preset
    from unibtf.model.decoder_training import decoder_l1_loss, reference_decoder_l1_loss

    width = {"generic": 4, "avx2": 8, "avx512": 16}[variant]
    assert kernels.isa == variant and kernels.vector_width == width
    torch.manual_seed(0)
    d = UniversalCodec(model_preset("cpu", 8)).train().decoder
    z, l = torch.randn(4100, 8), torch.rand(4100, 2)
    z[7, 3] = float("nan")
    with torch.inference_mode():
        fast = d._forward_fast(z, l, l, native=True)
        ref = d._forward_reference(z, l, l)
    assert torch.isnan(fast[7]).all() and torch.isfinite(fast[8:]).all()
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5, equal_nan=True)
    zb = torch.randn(6, 8, requires_grad=True)
    lb, tb = torch.rand(6, 300, 2), torch.randn(6, 300, 3)
    for loss in ("l1", "l2"):
        grads = []
        for fn in (lambda: decoder_l1_loss(d, zb, lb, lb, tb, 5.0, chunk=128, workers=2,
                                           native=True, loss=loss),
                   lambda: reference_decoder_l1_loss(d, zb, lb, lb, tb, 5.0, loss)):
            d.zero_grad()
            zb.grad = None
            fn().backward()
            grads.append([zb.grad.clone()] + [p.grad.clone() for p in d.parameters()])
        for a, b in zip(*grads):
            assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max())
    a, b = torch.randn(50, 700), torch.randn(700, 2 * width)
    out = kernels.gemm(a, b, torch.empty(50, 2 * width), threads=2)
    torch.testing.assert_close(out, a @ b, rtol=1e-4, atol=1e-3)


@pytest.mark.skipif(__import__("platform").machine() != "x86_64", reason="x86 variants")
def test_a_forced_variant_the_cpu_lacks_is_refused(kernels, tmp_path):
    missing = [v for v, runs in kernels.variants().items() if not runs]
    forced = missing[0] if missing else "sse9"
    script = ("from unibtf.model.native import describe, native_kernels\n"
              "print(describe())\n"
              "native_kernels()\n")
    env = {**os.environ, native_module.ISA_ENV: forced}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode != 0
    assert f"UNIBTF_NATIVE_ISA={forced}" in r.stdout and "UnibtfError" in r.stderr
    env[native_module.ISA_ENV] = "generic"
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0 and "generic variant (4-lane" in r.stdout, r.stderr


@pytest.mark.slow
def test_the_build_goes_to_the_cache_dir_and_is_reused(tmp_path, native_kernels,
                                                       monkeypatch):
    """A fresh cache builds the operators there (as `make install` does, through
    `describe()`), past the lock file a killed build left; a second process loads that
    build without compiling again."""
    script = ("from unibtf.model.native import build_directory, describe\n"
              "print(describe())\n"
              "print(build_directory())\n")
    env = {**os.environ, "UNIBTF_CACHE_DIR": str(tmp_path)}
    env.pop(native_module.ISA_ENV, None)
    monkeypatch.setenv("UNIBTF_CACHE_DIR", str(tmp_path))
    stale = native_module.build_directory() / "lock"  # cpp_extension's, from a killed build
    stale.parent.mkdir(parents=True)
    stale.touch()
    runs = []
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                           env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        runs.append(r.stdout.splitlines())
        lib = next(tmp_path.rglob("unibtf_native.so"))
        runs[-1].append(lib.stat().st_mtime_ns)
    (first, where, built), (again, where2, reused) = runs
    assert first.startswith("native kernels: ") and f"{native_kernels.isa} variant" in first
    assert first == again and where == where2 and where.startswith(str(tmp_path))
    assert built == reused  # not rebuilt
    assert not stale.exists()
