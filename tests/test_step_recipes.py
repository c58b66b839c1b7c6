"""Recipes stated in optimiser steps (``TrainRecipe.epoch_steps``): a small train split gets the recipe's
number of updates, not its number of passes; the stream of mini-batches behind it; the exponential
learning-rate schedule (STDAN's); what ``xtrack train`` records and how it resumes."""

from __future__ import annotations

import json
from dataclasses import replace

import polars as pl
import pytest
import torch
from test_xtrack_ctx import RUNNER, _synthetic_windows

from xtrack.cli.main import app
from xtrack.model import registry
from xtrack.model.batch import TENSOR_FIELDS, WindowBatch
from xtrack.model.recipe import steps_per_epoch
from xtrack.model.synthetic import highway_batch
from xtrack.model.training import (
    epoch_order,
    lr_lambda,
    make_optimizer,
    seed_everything,
    stream_order,
    train_epoch,
)

pytestmark = pytest.mark.usefixtures("one_thread")


def test_stream_order_cuts_one_stream_of_shuffled_passes_into_epochs():
    man = torch.tensor([0, 1, 2, 0, 0, 1, 0, 2, 0, 0])  # 10 windows
    S, B = 3, 4  # 12 windows per epoch: an epoch spans two passes
    epochs = [stream_order(man, "uniform", 5, e, S, B) for e in range(1, 6)]
    assert all(o.shape == (S * B,) for o in epochs)
    stream = torch.cat(epochs)  # 60 = 6 passes of 10
    for p in range(6):
        assert torch.equal(stream[10 * p:10 * (p + 1)], epoch_order(man, "uniform", 5, p + 1))
        assert sorted(stream[10 * p:10 * (p + 1)].tolist()) == list(range(10))  # every window once per pass
    # a function of its arguments: a resumed run draws what an uninterrupted one would have
    assert torch.equal(stream_order(man, "uniform", 5, 4, S, B), epochs[3])
    assert not torch.equal(stream_order(man, "uniform", 6, 4, S, B), epochs[3])
    # balanced sampling draws each pass with replacement, the stream is cut the same way
    bal = torch.cat([stream_order(man, "balanced", 5, e, S, B) for e in (1, 2)])
    assert torch.equal(bal[:10], epoch_order(man, "balanced", 5, 1)) and torch.equal(bal[10:20], epoch_order(man, "balanced", 5, 2))
    with pytest.raises(ValueError):
        stream_order(man[:0], "uniform", 5, 1, S, B)


def _expanded(one: WindowBatch, n: int) -> WindowBatch:
    """``n`` copies of a one-window batch as expanded views (no memory for 30,000 windows)."""
    def grow(t):
        return None if t is None else t.expand(n, *t.shape[1:])  # (fut_mask None: every step exists)

    return WindowBatch(**{f: grow(getattr(one, f)) for f in TENSOR_FIELDS}, dt_s=one.dt_s)


def _updates(model, batch: WindowBatch, rec) -> tuple[int, int, int]:
    """Train ``model`` on ``batch`` the way ``pipeline.train`` turns ``rec`` into updates (steps per epoch,
    the epoch's order, the loss schedule, ``train_epoch``); returns (steps train_epoch ran, Adam's step count,
    the model's own count of training losses)."""
    opt = make_optimizer(model, rec.optimizer, rec.lr, rec.weight_decay)
    n_batches = steps_per_epoch(batch.batch_size, rec.batch_size, rec.min_epoch_steps, rec.epoch_steps)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(rec.schedule, n_batches * rec.epochs, rec.warmup_frac,
                                                             rec.min_lr_ratio, rec.lr_decay, n_batches))
    ran = 0
    for epoch in range(1, rec.epochs + 1):
        model.set_epoch(epoch - 1)
        order = stream_order(batch.maneuver, rec.sampling, 0, epoch, rec.epoch_steps, rec.batch_size)
        _, steps, _ = train_epoch(model, opt, batch, rec.batch_size, order, scheduler=sched, grad_clip=rec.grad_clip)
        ran += steps
    adam = int(opt.state[next(model.parameters())]["step"])
    return ran, adam, int(model.train_steps)


def test_a_recipe_in_steps_gives_the_same_updates_on_300_and_30000_train_windows():
    # CS-LSTM's recipe, stated in optimiser steps, with a budget small enough for a test: 3 epochs of 4
    # steps (2 of them MSE pre-training, CS-LSTM's 5 pre-training epochs cut to fit)
    rec = replace(registry.recipe("cs-lstm"), epochs=3, epoch_steps=4, batch_size=8)
    small = highway_batch(300, seed=0)
    big = _expanded(small.index(slice(0, 1)), 30_000)
    counts = []
    for batch in (small, big):
        seed_everything(0)
        model = registry.build_model(replace(registry.preset("cs-lstm"), pretrain_epochs=2))
        model.fit_normalization(small)
        counts.append(_updates(model, batch, rec))
        assert model.use_nll  # the pre-training phase (2 epochs = 8 steps) ended on both
    assert counts[0] == counts[1] == (12, 12, 12)
    # the same recipe counted in passes (epoch_steps 0) would give them 38 and 3,750 steps per epoch
    assert steps_per_epoch(300, 8, 0, 0) == 38 and steps_per_epoch(30_000, 8, 0, 0) == 3750
    # (min_epoch_steps 50: 2 passes of 38 = 75 steps; epoch_steps overrides it)
    assert steps_per_epoch(300, 8, 50, 0) == 75 and steps_per_epoch(30_000, 8, 50, 4) == 4


def test_every_baseline_recipe_is_stated_in_steps():
    for name in registry.preset_names():
        if name.split("-")[0] in ("cs", "two", "mha", "stdan", "wsip"):
            r = registry.recipe(name)
            assert r.epoch_steps > 0 and 2000 <= r.epochs * r.epoch_steps <= 2010, name
    # the paper's presets and x-track-ctx's recipe count epochs as passes, as before
    for name in ("x-track", "x-traj", "x-track-lstm-lstm", "x-track-ctx"):
        assert registry.recipe(name).epoch_steps == 0, name


def test_exponential_schedule_decays_once_per_epoch():
    f = lr_lambda("exponential", 9, 0.0, 0.0, decay=0.5, epoch_steps=3)
    assert [f(k) for k in range(9)] == [1, 1, 1, 0.5, 0.5, 0.5, 0.25, 0.25, 0.25]
    assert lr_lambda("constant", 9, 0.0, 0.0, decay=0.5, epoch_steps=3)(8) == 1.0  # decay is for "exponential" only
    with pytest.raises(ValueError):
        lr_lambda("step", 9, 0.0, 0.0)


def test_train_with_epoch_steps_records_resumes_and_decays(tmp_path):
    w = tmp_path / "windows.parquet"
    _synthetic_windows(w)  # 16 train windows
    args = ["--model", "cs-lstm", "--batch-size", "3", "--epoch-steps", "7", "--schedule", "exponential",
            "--lr-decay", "0.5", "--lr", "0.002", "--device", "cpu"]
    full = tmp_path / "full"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(full), "--epochs", "3", *args])
    assert r.exit_code == 0, r.output
    assert "3 epochs x 7 optimiser steps = 21 updates of 3 windows (1.31 passes over the 16 train windows" in r.stderr
    ck = torch.load(full / "last.pt", weights_only=True)
    assert ck["scheduler"]["last_epoch"] == 21 and int(ck["state_dict"]["train_steps"]) == 21
    cfg = json.loads((full / "train_config.json").read_text())["train"]
    assert (cfg["epoch_steps"], cfg["lr_decay"], cfg["schedule"]) == (7, 0.5, "exponential")
    m = pl.read_parquet(full / "metrics.parquet")
    assert m["lr"].to_list() == pytest.approx([0.001, 0.0005, 0.00025])  # lr after each epoch: 0.002 x 0.5^e
    # two epochs, then resumed for the third: the same updates, the same weights and metrics
    part = tmp_path / "part"
    assert RUNNER.invoke(app, ["train", str(w), "--out", str(part), "--epochs", "2", *args]).exit_code == 0
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(part), "--epochs", "3", "--resume"])
    assert r.exit_code == 0, r.output
    resumed = torch.load(part / "last.pt", weights_only=True)
    assert resumed["scheduler"]["last_epoch"] == 21
    assert all(torch.equal(resumed["state_dict"][k], ck["state_dict"][k]) for k in ck["state_dict"])
    assert pl.read_parquet(part / "metrics.parquet").drop("seconds", strict=False).equals(m.drop("seconds", strict=False))
    for opt, val in (("--epoch-steps", "-1"), ("--lr-decay", "0"), ("--lr-decay", "1.5")):
        r = RUNNER.invoke(app, ["train", str(w), "--out", str(tmp_path / "bad"), opt, val, "--device", "cpu"])
        assert r.exit_code == 2 and opt in r.stderr, r.output
