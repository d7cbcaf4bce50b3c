from dataclasses import replace

import numpy as np
import pytest
import torch

import unibtf
from unibtf.baselines.custom_network import (
    CustomNetwork,
    CustomNetworkConfig,
    material_training_values,
    train_custom_network,
)
from unibtf.preprocess import LogStandardize


def test_architecture_is_conv_maxpool_encoder_and_the_shared_decoder_design():
    net = CustomNetwork(6561)
    kinds = [type(m).__name__ for m in net.features]
    assert kinds.count("Conv1d") == 3 and kinds.count("MaxPool1d") == 3
    assert kinds[-1] == "AdaptiveMaxPool1d"
    assert net.latent_size == 8
    hidden = [l.out_features for l in net.decoder.linear_layers()]
    assert hidden == [106, 106, 106, 106, 3]
    z = net.encode_preprocessed(torch.randn(2, 6561, 3))
    assert z.shape == (2, 8)
    with pytest.raises(unibtf.UnibtfError, match="6561 pairs"):
        net.encode_preprocessed(torch.randn(2, 169, 3))


def test_training_on_one_material_reduces_its_error(random_btf):
    # a structured material: albedo x a lobe, so an 8-float code can explain it
    s = random_btf.sampling
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.05, 0.8, size=(6, 5, 1, 3))
    lobe = 0.2 + s.light[:, 2] * s.view[:, 2]
    btf = unibtf.ArrayBtf((albedo * lobe[None, None, :, None]).astype(np.float32), s)
    pre = LogStandardize.fit([btf.values])
    _, y = material_training_values(btf, pre)
    cfg = CustomNetworkConfig(steps=150, batch=8, loss_pairs=64, lr=3e-3)
    untrained = CustomNetwork(len(s), cfg)
    net, record = train_custom_network(btf, pre, cfg)
    yt = torch.from_numpy(y)
    ls = torch.as_tensor(s.light_stereo, dtype=torch.float32)
    vs = torch.as_tensor(s.view_stereo, dtype=torch.float32)

    def mse(model):
        with torch.inference_mode():
            z = model.encode_preprocessed(yt)
            zz = z[:, None].expand(-1, len(s), -1).reshape(-1, 8)
            pred = model.decode_preprocessed(zz, ls.repeat(30, 1), vs.repeat(30, 1))
            return float(torch.mean((pred - yt.reshape(-1, 3)) ** 2))

    before, after = mse(untrained), mse(net)
    assert after < 0.25 * before, (before, after)
    assert record["texels"] == 30 and record["pairs"] == 169 and record["seconds"] > 0


def _albedo_btf(sampling, seed):
    """A 6 x 5 material of random albedos lit by 0.2 + cos(light): a learnable signal, and
    its fitted preprocessing."""
    albedo = np.random.default_rng(seed).uniform(0.05, 0.8, size=(6, 5, 1, 3))
    btf = unibtf.ArrayBtf((albedo * (0.2 + sampling.light[:, 2])[None, None, :, None]).astype(
        np.float32), sampling)
    return btf, LogStandardize.fit([btf.values])


def test_until_converged_stops_on_a_plateau_and_says_so(random_btf):
    btf, pre = _albedo_btf(random_btf.sampling, 1)
    cfg = CustomNetworkConfig(batch=8, loss_pairs=64, lr=3e-3, check_every=20, patience=1,
                              lr_drops=2, plateau_tolerance=0.05, max_steps=4000)
    assert cfg.steps is None  # the default: until converged
    _, record = train_custom_network(btf, pre, cfg)
    assert record["stopped_by"] == "converged"
    assert 40 <= record["steps"] < 4000 and record["steps"] % 20 == 0
    # with a cap it cannot reach, it stops at the cap and does not claim convergence
    _, capped = train_custom_network(btf, pre, replace(cfg, max_steps=40, lr_drops=99))
    assert capped["steps"] == 40 and capped["stopped_by"] == "steps"
    # a fixed budget is that many steps, as before
    _, fixed = train_custom_network(btf, pre, replace(cfg, steps=30))
    assert fixed["steps"] == 30 and fixed["stopped_by"] == "steps"


def test_a_collapsed_run_is_not_called_converged_and_starts_again(random_btf):
    # at lr 0.3 Adam diverges at once: a plateau no better than each pair's mean
    btf, pre = _albedo_btf(random_btf.sampling, 2)
    cfg = CustomNetworkConfig(batch=8, loss_pairs=64, lr=0.3, check_every=20, patience=1,
                              lr_drops=1, lr_decay=1e-2, max_steps=3000, restarts=0)
    _, dead = train_custom_network(btf, pre, cfg)
    assert dead["stopped_by"] == "collapsed" and dead["restarts"] == 0
    assert dead["final_loss_mse"] >= dead["per_pair_mean_loss_mse"] > 0
    # with a restart (at lr 0.3 * 1e-2 = 3e-3) it trains and converges below that mean
    _, again = train_custom_network(btf, pre, replace(cfg, restarts=1))
    assert again["restarts"] == 1 and again["stopped_by"] == "converged", again
    assert again["final_loss_mse"] < again["per_pair_mean_loss_mse"]


def test_plateau_rule_drops_the_rate_then_stops():
    from unibtf.baselines.custom_network import _Plateau

    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    rule = _Plateau(CustomNetworkConfig(patience=2, lr_drops=2, lr_decay=0.5,
                                        plateau_tolerance=0.01))
    assert not rule.check(1.0, opt) and not rule.check(0.5, opt)  # progress
    assert not rule.check(0.499, opt)  # < 1 %: stale once
    assert not rule.check(0.499, opt) and opt.param_groups[0]["lr"] == 0.5  # first drop
    assert not rule.check(0.3, opt)  # progress resets
    assert not rule.check(0.3, opt)
    assert rule.check(0.3, opt)  # second drop: converged
