"""The native MLP (`unibtf.model.dense_mlp`): the same outputs and gradients as its
nn.Sequential under autograd, and the angular MLP takes it on the CPU."""

import pytest
import torch
from torch import nn

from unibtf.model import UniversalCodec, model_preset
from unibtf.model.dense_mlp import native_mlp


@pytest.fixture(autouse=True)
def kernels(native_kernels):
    return native_kernels


def _mlp(dims, seed):
    torch.manual_seed(seed)
    mods = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        mods += [nn.Linear(a, b)] + ([nn.ReLU()] if i < len(dims) - 2 else [])
    return nn.Sequential(*mods)


@pytest.mark.parametrize("dims,rows,input_grad", [((4, 128, 128, 384), 1024, False),
                                                  ((4, 32, 48), 7, True),
                                                  ((16, 64, 32, 16), 300, True),
                                                  ((5, 16), 2000, False)])
def test_outputs_and_gradients_equal_autograd(dims, rows, input_grad):
    net = _mlp(dims, seed=rows)
    layers = [m for m in net if isinstance(m, nn.Linear)]
    x = torch.randn(rows, dims[0]).requires_grad_(input_grad)
    g_out = torch.randn(rows, dims[-1])
    results = []
    for run in (lambda: net(x), lambda: native_mlp(x, layers)):
        net.zero_grad()
        x.grad = None
        y = run()
        assert y is not None
        y.backward(g_out)
        results.append([y.detach()] + [p.grad.clone() for p in net.parameters()]
                       + ([x.grad.clone()] if input_grad else []))
    assert "NativeMLP" in type(native_mlp(x, layers).grad_fn).__name__
    for ours, ref in zip(results[1], results[0]):
        scale = float(ref.abs().max())
        assert scale > 0 and float((ours - ref).abs().max()) <= 2e-5 * scale


def test_without_gradients_it_is_the_plain_forward():
    net = _mlp((4, 32, 16), seed=1)
    x = torch.randn(50, 4)
    with torch.no_grad():
        y = native_mlp(x, [m for m in net if isinstance(m, nn.Linear)])
        torch.testing.assert_close(y, net(x), rtol=1e-5, atol=1e-6)
    assert y.grad_fn is None


def test_it_declines_what_it_does_not_cover():
    net = _mlp((4, 20, 16), seed=2)  # 20 outputs: off the vector width
    layers = [m for m in net if isinstance(m, nn.Linear)]
    assert native_mlp(torch.randn(8, 4), layers) is None
    net16 = _mlp((4, 16), seed=3).double()
    assert native_mlp(torch.randn(8, 4, dtype=torch.float64), list(net16)) is None


def test_the_angular_mlp_runs_on_it_and_training_reduces_a_loss(monkeypatch):
    import unibtf.model.angular as angular

    calls = []
    monkeypatch.setattr(angular, "native_mlp",
                        lambda x, layers: calls.append(1) or native_mlp(x, layers))
    codec = UniversalCodec(model_preset("cpu", 16)).train()
    x = torch.rand(256, 4) * 2 - 1
    target = torch.randn(256, 3, codec.config.angular_width) * 0.1
    opt = torch.optim.Adam(codec.angular.parameters(), lr=1e-3)
    losses = []
    for _ in range(20):
        loss = ((codec.angular_weights(x) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert len(calls) == 20 and losses[-1] < 0.9 * losses[0]
