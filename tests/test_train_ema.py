"""The weights' moving average (train.ema_decay): known weights give the known average, training itself
is untouched, checkpoints carry the average for inference and the trained weights for an exact resume."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from mpf6d.checkpoint import load_checkpoint, save_weights_only
from mpf6d.config import load_config
from mpf6d.errors import ConfigError
from mpf6d.training.run_log import read_metrics
from mpf6d.training.trainer import train
from mpf6d.training.weight_average import WeightAverage, ema_decay_at
from train_data import write_bop
from train_fast import FAST, one_thread  # noqa: F401 (fixture)

pytestmark = pytest.mark.usefixtures("one_thread")


def _set(net: nn.Sequential, w: float, mean: float, count: int) -> None:
    with torch.no_grad():
        net[0].weight.fill_(w)
        net[0].bias.fill_(w)
        net[1].running_mean.fill_(mean)
        net[1].num_batches_tracked.fill_(count)


def test_average_follows_the_warmed_up_decay_and_averages_batchnorm_statistics():
    net = nn.Sequential(nn.Linear(2, 3), nn.BatchNorm1d(3))
    _set(net, 1.0, 0.0, 0)
    ema = WeightAverage(net, decay=0.9)
    assert not ema.module.training and not any(p.requires_grad for p in ema.module.parameters())
    ema.update(net)  # the first update copies
    assert ema.updates == 1 and float(ema.module[0].weight[0, 0]) == 1.0
    expect_w, expect_mean = 1.0, 0.0
    for n, (w, mean, count) in enumerate([(3.0, 2.0, 5), (-1.0, 4.0, 9), (0.5, 1.0, 12)], start=1):
        _set(net, w, mean, count)
        ema.update(net)
        d = min(0.9, (1 + n) / (10 + n))
        assert d == ema_decay_at(0.9, n)
        expect_w = d * expect_w + (1 - d) * w
        expect_mean = d * expect_mean + (1 - d) * mean
        assert float(ema.module[0].weight[1, 1]) == pytest.approx(expect_w, rel=1e-6)
        assert float(ema.module[0].bias[2]) == pytest.approx(expect_w, rel=1e-6)
        assert float(ema.module[1].running_mean[0]) == pytest.approx(expect_mean, rel=1e-6, abs=1e-7)
        assert int(ema.module[1].num_batches_tracked) == count  # counters are copied, not averaged
    # (1 + n) / (10 + n) reaches 0.9 at n = 80: from there on the decay is the one asked for
    assert ema_decay_at(0.9, 3) == pytest.approx(4 / 13) and ema_decay_at(0.9, 200) == 0.9
    assert float(net[0].weight.detach()[0, 0]) == 0.5  # the trained network is left alone


def test_average_is_torch_averaged_model_s_with_the_same_decay():
    """The fused update gives what torch.optim.swa_utils.AveragedModel(use_buffers=True) gives with an EMA
    of the same warmed-up decay, on a network with BatchNorm, over a few SGD steps."""
    from torch.optim.swa_utils import AveragedModel

    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 2, 1))
    ours = WeightAverage(net, decay=0.7)

    def ema(avg, cur, n):
        return cur if not avg.is_floating_point() else torch.lerp(avg, cur, 1.0 - ema_decay_at(0.7, int(n)))

    ref = AveragedModel(net, avg_fn=ema, use_buffers=True)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    for _ in range(6):
        opt.zero_grad()
        net(torch.randn(2, 3, 8, 8)).square().mean().backward()
        opt.step()
        ours.update(net)
        ref.update_parameters(net)
    for (name, a), b in zip(ours.module.state_dict().items(), ref.module.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-7), name
    assert int(ours.module[1].num_batches_tracked) == 6


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.5, 1.5])
def test_a_decay_outside_zero_one_is_refused(decay):
    with pytest.raises(ConfigError, match=r"train\.ema_decay must be in \(0, 1\)"):
        WeightAverage(nn.Linear(1, 1), decay)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_bop(tmp_path_factory.mktemp("ema") / "ds", num_frames=6, split="train_synth")


def _float_state(state: dict) -> dict:
    return {k: v for k, v in state.items() if v.is_floating_point()}


def test_checkpoints_carry_the_average_and_training_is_unchanged(data, tmp_path):
    """The same run with and without the average trains bit-identical weights; the checkpoint's weights
    (those eval, export and --init read) are the average, validated as such, and a weights-only copy
    keeps the average only."""
    base = FAST + ["train.epochs=2", "train.val_every=1", "train.max_steps=5"]
    plain = train(load_config("small", base + ["train.ema_decay=null"]), data, tmp_path / "plain", split="train_synth")
    avg = train(load_config("small", base + ["train.ema_decay=0.5"]), data, tmp_path / "ema", split="train_synth")
    assert plain.step == avg.step == 5
    # where the steps' time went: the trainer's phases, the average's among them, within the step time
    from mpf6d.training.trainer import STEP_PHASES

    phases = {k: avg.perf[f"phase_{k}_s"] for k in STEP_PHASES}
    assert phases["ema"] > 0 and plain.perf["phase_ema_s"] == 0 and phases["forward"] > 0 and phases["backward"] > 0
    assert phases["seg_updates"] > 0  # small: two segmentation updates a step
    assert sum(phases.values()) <= avg.perf["step_time_s"] * 1.001
    p, a = load_checkpoint(tmp_path / "plain" / "last.pt"), load_checkpoint(tmp_path / "ema" / "last.pt")
    trained = a.train_state["train_model"]
    assert a.train_state["ema"] == {"updates": 5, "decay": 0.5}
    assert all(torch.equal(p.model_state[k], trained[k]) for k in p.model_state)
    floats = _float_state(trained)
    differ = [k for k in floats if not torch.equal(a.model_state[k], floats[k])]
    assert len(differ) > len(floats) // 2  # the average lags the trained weights
    # the validation scored the average: its seg loss is not the plain run's
    assert a.metrics["val/seg_loss"] != pytest.approx(p.metrics["val/seg_loss"], rel=1e-9)
    # a checkpoint re-validated as the benches do (a Trainer of its config, its weights loaded) scores what
    # the run logged: the average is what was validated and what was saved
    from mpf6d.training.distributed import DistContext
    from mpf6d.training.trainer import Trainer, plan_run

    cfg = load_config("small", base + ["train.ema_decay=0.5"])
    again = Trainer(plan_run(cfg, data, tmp_path / "again", split="train_synth"), DistContext())
    again.load_weights(a.model_state)
    assert again.validate()["val/seg_loss"] == pytest.approx(a.metrics["val/seg_loss"], rel=1e-6)
    copy = load_checkpoint(save_weights_only(tmp_path / "ema" / "last.pt", tmp_path / "copy.pt"))
    assert "train_model" not in copy.train_state and "ema" not in copy.train_state
    assert all(torch.equal(copy.model_state[k], a.model_state[k]) for k in a.model_state)


def test_resumed_run_continues_the_average_exactly(data, tmp_path):
    over = FAST + ["train.epochs=50", "train.val_every=50", "train.ema_decay=0.8"]
    train(load_config("small", over + ["train.max_steps=5"]), data, tmp_path / "full", split="train_synth")
    train(load_config("small", over + ["train.max_steps=2"]), data, tmp_path / "part", split="train_synth")
    train(load_config("small", over + ["train.max_steps=5"]), data, tmp_path / "part", split="train_synth",
          resume=True)
    f, r = load_checkpoint(tmp_path / "full" / "last.pt"), load_checkpoint(tmp_path / "part" / "last.pt")
    assert r.train_state["ema"]["updates"] == 5
    for k, v in _float_state(f.model_state).items():
        assert torch.allclose(r.model_state[k], v, atol=1e-6), k
    for k, v in _float_state(f.train_state["train_model"]).items():
        assert torch.allclose(r.train_state["train_model"][k], v, atol=1e-6), k


def test_validating_more_often_leaves_the_training_unchanged(data, tmp_path):
    """Validation draws from its own generators only (the segmentation's dropout, the points and the
    crops train from the run's streams), so how often a run validates changes none of its trained weights:
    the demo may validate every other epoch and still train as the lever runs did."""
    base = FAST + ["train.epochs=2", "train.max_steps=5", "train.ema_decay=null", "model.seg_dropout=0.5"]
    rare = train(load_config("small", base + ["train.val_every=2"]), data, tmp_path / "rare", split="train_synth")
    often = train(load_config("small", base + ["train.val_every_steps=1"]), data, tmp_path / "often",
                  split="train_synth")
    assert rare.step == often.step == 5
    r, o = load_checkpoint(tmp_path / "rare" / "last.pt"), load_checkpoint(tmp_path / "often" / "last.pt")
    assert all(torch.equal(r.model_state[k], o.model_state[k]) for k in r.model_state)
    # and the runs did validate differently: every step (and at the end) against once at the end
    vals = {name: sum(1 for m in read_metrics(tmp_path / name) if m["name"] == "val/seg_loss")
            for name in ("rare", "often")}
    assert vals["often"] >= 5 > vals["rare"] >= 1
