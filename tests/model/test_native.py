"""The native kernels: their GEMM equals torch's at every tile shape, the build is
cached per source, and without a compiler the package reports why and keeps working."""

import os
import subprocess
import sys

import pytest
import torch

import unibtf.model.native as native_module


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


def test_build_is_cached_per_source(kernels, tmp_path, monkeypatch):
    monkeypatch.setenv("UNIBTF_CACHE_DIR", str(tmp_path))
    cc = native_module._compiler()
    first = native_module._build(cc)
    mtime = first.stat().st_mtime_ns
    assert native_module._build(cc) == first and first.stat().st_mtime_ns == mtime
    changed = tmp_path / "native_mlp.c"
    changed.write_text(native_module.SOURCE.read_text() + "\n/* changed */\n")
    monkeypatch.setattr(native_module, "SOURCE", changed)
    second = native_module._build(cc)
    assert second != first and second.is_file()
    assert not list(tmp_path.glob("*.tmp"))  # no half-written builds left


@pytest.mark.parametrize("env,reason", [({"CC": "/nonexistent/cc"}, "no C compiler"),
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
    assert not list(tmp_path.glob("*.so"))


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


@pytest.mark.skipif(__import__("platform").machine() != "x86_64", reason="x86 flags")
@pytest.mark.parametrize("flags,width", [("-mno-avx512f", 8),
                                         ("-mno-avx512f -mno-avx2 -mno-fma", 4)])
def test_narrower_vector_builds_decode_and_train_like_the_reference(native_kernels,
                                                                    tmp_path, flags, width):
    """The AVX2 (8 lanes) and generic (4 lanes) kernels, built here with the wider
    instructions switched off, on the decoder's inference, its training pass and a GEMM."""
    script = (
        "import torch\n"
        "from unibtf.model import UniversalCodec, model_preset\n"
        "from unibtf.model.native import native_kernels\n"
        "from unibtf.model.decoder_training import decoder_l1_loss, reference_decoder_l1_loss\n"
        "k = native_kernels()\n"
        "torch.manual_seed(0)\n"
        "d = UniversalCodec(model_preset('cpu', 8)).train().decoder\n"
        "z, l = torch.randn(4100, 8), torch.rand(4100, 2)\n"
        "with torch.inference_mode():\n"
        "    e1 = (d._forward_fast(z, l, l, native=True) - d._forward_reference(z, l, l)).abs().max()\n"
        "zb = torch.randn(6, 8, requires_grad=True)\n"
        "lb, tb = torch.rand(6, 300, 2), torch.randn(6, 300, 3)\n"
        "grads = []\n"
        "for fn in (lambda: decoder_l1_loss(d, zb, lb, lb, tb, 1.0, chunk=128, native=True),\n"
        "           lambda: reference_decoder_l1_loss(d, zb, lb, lb, tb, 1.0)):\n"
        "    d.zero_grad(); zb.grad = None; fn().backward()\n"
        "    grads.append([zb.grad.clone()] + [p.grad.clone() for p in d.parameters()])\n"
        "e2 = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(*grads))\n"
        "a, b = torch.randn(50, 700), torch.randn(700, 2 * k.vector_width)\n"
        "e3 = (k.gemm(a, b, torch.empty(50, 2 * k.vector_width), threads=2) - a @ b).abs().max()\n"
        "print(k.vector_width, float(e1), e2, float(e3))\n")
    env = {**os.environ, "UNIBTF_CACHE_DIR": str(tmp_path), "UNIBTF_NATIVE_CFLAGS": flags}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       env=env, timeout=180)
    assert r.returncode == 0, r.stderr
    vw, e1, e2, e3 = r.stdout.split()
    assert int(vw) == width
    assert float(e1) < 1e-5 and float(e2) < 1e-5 and float(e3) < 1e-3
