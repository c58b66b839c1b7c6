"""X-TRACK-ctx (the recommended preset): residual controls start at CV, context features by hand, masking,
the mirror augmentation, the training recipe and `train --init`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.model import registry
from xtrack.model.augment import MIRROR_SLOTS, mirror
from xtrack.model.batch import WindowBatch
from xtrack.model.physics import predict_baseline
from xtrack.model.recipe import TrainRecipe, epoch_passes
from xtrack.model.training import epoch_order, lr_lambda, train_epoch
from xtrack.model.xnet import synthetic_batch
from xtrack.model.xtrack_ctx import PRESETS, CtxConfig, context_features
from xtrack.pipeline import schema
from xtrack.pipeline.checkpoint import load_checkpoint, model_from_checkpoint
from xtrack.pipeline.windows import load_windows

RUNNER = CliRunner(env={"COLUMNS": "300"})


def _untrained(name: str = "x-track-ctx"):
    torch.manual_seed(0)
    m = registry.build_model(registry.preset(name))
    return m.eval()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_untrained_model_is_constant_velocity_on_real_windows(name, us101_windows):
    batch, _, _ = load_windows(us101_windows)
    assert batch.batch_size > 50
    with torch.no_grad():
        out = _untrained(name)(batch)
    cv = predict_baseline("cv", batch)
    if out.modes is None:
        assert (out.xy - cv.xy).abs().max() < 1e-5
        assert out.controls.abs().max() == 0.0
    else:  # multi-modal: a small random control head (mode_head_init_std) splits the modes; each within cm of CV
        assert (out.modes.xy - cv.xy[:, None]).abs().max() < 0.1
        assert (out.modes.xy[:, 0] - out.modes.xy[:, 1]).abs().max() > 1e-4


def test_untrained_model_is_constant_velocity_on_synthetic_windows():
    b = synthetic_batch(64, seed=4)
    with torch.no_grad():
        out = _untrained()(b)
    assert (out.xy - predict_baseline("cv", b).xy).abs().max() < 1e-5


def _one_window() -> WindowBatch:
    """One window, hand-made: target at (0, 0) moving at 20 m/s along x; its preceding vehicle 30 m ahead
    and 0.5 m to the right at 18 m/s; a left-alongside vehicle; every other slot empty."""
    S, T = schema.N_SLOTS, 16
    traj = torch.zeros(1, S, T, 4)
    head = torch.zeros(1, S, T)
    mask = torch.zeros(1, S, T, dtype=torch.bool)
    t = torch.arange(T) * 0.2 - 3.0  # t0 = 0 at the last step
    traj[0, 0, :, 0], traj[0, 0, :, 2] = 20.0 * t, 20.0
    traj[0, 1, :, 0], traj[0, 1, :, 1], traj[0, 1, :, 2] = 30.0 + 18.0 * t, 0.5, 18.0
    traj[0, 1, :, 3] = -1.0  # braking
    traj[0, 4, :, 0], traj[0, 4, :, 1], traj[0, 4, :, 2] = 20.0 * t, -3.5, 20.0
    head[0, 4] = -0.1  # drifting left (negative local heading)
    mask[0, [0, 1, 4]] = True
    valid = mask.any(-1)
    size = torch.zeros(1, S, 2)
    size[0, [0, 1, 4]] = torch.tensor([4.5, 1.8])
    lane_off = torch.zeros(1, S, T)
    lane_off[0, 4] = -0.4
    lane_known = mask.clone()
    kin = torch.zeros(1, S, T, 2)
    kin[0, 1, :, 0] = -1.0
    kin[0, 4, :, 1] = 0.02
    fut = torch.stack([20.0 * 0.2 * torch.arange(1, 26), torch.linspace(0.0, 1.0, 25)], -1)[None]
    return WindowBatch(
        hist_traj=traj, hist_kin=kin, hist_mask=mask, slot_valid=valid, slot_ghost=torch.zeros(1, S, dtype=torch.bool),
        grid_cell=torch.tensor([[-1, 25, -1, -1, 18, -1, -1, -1, -1]]), fut_xy=fut,
        fut_kin=torch.zeros(1, 25, 2), fut_state=torch.stack([torch.full((25,), 20.0), torch.full((25,), 0.05)], -1)[None],
        init_state=torch.tensor([[0.0, 0.0, 20.0, 0.0]]), maneuver=torch.tensor([2]), hist_heading=head,
        hist_lane_offset=lane_off, hist_lane_known=lane_known, slot_size=size, dt_s=0.2,
    ).validate()


def test_context_features_by_hand():
    f = context_features(_one_window())[0]  # (S, T_h, 15)
    sc = torch.tensor(CtxConfig.feature_scales)
    pre = f[1, -1] * sc  # the preceding vehicle at t0, unscaled
    assert pre[0].item() == pytest.approx(30.0)  # 30 m ahead of the target's t0 position
    assert pre[1].item() == pytest.approx(0.5)
    assert pre[2].item() == pytest.approx(30.0) and pre[3].item() == pytest.approx(0.5)  # gap at the same step
    assert pre[4].item() == pytest.approx(18.0) and pre[6].item() == pytest.approx(-2.0)  # closing at 2 m/s
    assert pre[8].item() == pytest.approx(-1.0)
    assert pre[12].item() == pytest.approx(4.5) and pre[14].item() == 1.0
    first = f[1, 0] * sc  # 3 s earlier: the gap was 30 + 2 * 3 = 36 m
    assert first[2].item() == pytest.approx(36.0)
    left = f[4, -1] * sc
    assert left[5].item() == pytest.approx(20.0 * math.sin(-0.1), abs=1e-5)  # lateral speed from heading
    assert left[9].item() == pytest.approx(0.02) and left[10].item() == pytest.approx(-0.4) and left[11] == 1.0
    assert f[2].abs().sum() == 0 and f[8].abs().sum() == 0  # empty slots are all zero


def test_absent_and_ghost_slots_get_no_attention_and_change_nothing():
    b = _one_window()
    m = _untrained()
    with torch.no_grad():
        out = m(b)
    for a in out.attention:  # (1, S, heads)
        assert torch.allclose(a.sum(1), torch.ones(1, a.shape[2]))
        assert a[0, [2, 3, 5, 6, 7, 8]].abs().max() == 0.0
        assert a[0, [0, 1, 4]].min() > 0
    # make slot 2 a ghost (a copy of the target flagged as such, the paper's padding): nothing changes
    g = WindowBatch(**{**b.__dict__, "slot_ghost": b.slot_ghost.clone(), "slot_valid": b.slot_valid.clone(),
                       "hist_traj": b.hist_traj.clone(), "hist_mask": b.hist_mask.clone()})
    g.slot_ghost[0, 2] = True
    g.slot_valid[0, 2] = True
    g.hist_traj[0, 2] = b.hist_traj[0, 0]
    g.hist_mask[0, 2] = True
    torch.manual_seed(1)
    with torch.no_grad():
        for p in m.head.parameters():
            p.normal_(0.0, 0.1)  # a non-trivial head, so the context matters for the output
        o1, o2 = m(b), m(g)
    assert torch.allclose(o1.xy, o2.xy, atol=1e-6)


def test_mirror_swaps_sides_labels_and_lateral_signs():
    b = _one_window()
    m = mirror(b)
    assert m.maneuver.tolist() == [1]  # right lane change -> left
    assert m.slot_valid[0].tolist() == b.slot_valid[0, list(MIRROR_SLOTS)].tolist()
    assert m.slot_valid[0, 7] and not m.slot_valid[0, 4]  # left alongside (4) -> right alongside (7)
    assert torch.equal(m.hist_traj[0, 7, :, 1], -b.hist_traj[0, 4, :, 1])  # y = +3.5 m now
    assert torch.equal(m.hist_traj[0, 7, :, 0], b.hist_traj[0, 4, :, 0])
    assert torch.equal(m.hist_heading[0, 7], -b.hist_heading[0, 4])
    assert torch.equal(m.hist_kin[0, 7, :, 1], -b.hist_kin[0, 4, :, 1])
    assert torch.equal(m.hist_lane_offset[0, 7], -b.hist_lane_offset[0, 4])
    assert torch.equal(m.fut_xy[..., 1], -b.fut_xy[..., 1]) and torch.equal(m.fut_xy[..., 0], b.fut_xy[..., 0])
    assert torch.equal(m.fut_state[..., 1], -b.fut_state[..., 1])
    # grid: preceding cell 25 = row 8, col 1 stays; left-alongside cell 18 = row 6 col 0 -> col 2 = 20, in slot 7
    assert m.grid_cell[0].tolist() == [-1, 25, -1, -1, -1, -1, -1, 20, -1]
    # an involution, and a mask mirrors only its rows
    mm = mirror(m)
    for f in ("hist_traj", "fut_xy", "grid_cell", "maneuver", "hist_heading", "slot_size"):
        assert torch.equal(getattr(mm, f), getattr(b, f)), f
    two = WindowBatch(**{k: torch.cat([v, v]) if isinstance(v, torch.Tensor) else v for k, v in b.__dict__.items()})
    half = mirror(two, torch.tensor([False, True]))
    assert half.maneuver.tolist() == [2, 1]


def test_recipe_schedule_and_balanced_sampling():
    f = lr_lambda("cosine", 100, 0.1, 0.0)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)  # linear warm-up over 10 steps
    assert f(10) == pytest.approx(1.0) and f(55) == pytest.approx(0.5, abs=1e-9) and f(100) == pytest.approx(0.0)
    assert lr_lambda("constant", 100, 0.0, 0.0)(50) == 1.0
    man = torch.tensor([0] * 90 + [1] * 6 + [2] * 4)
    o = epoch_order(man, "balanced", 0, 1)
    counts = torch.bincount(man[torch.cat([epoch_order(man, "balanced", 0, e) for e in range(1, 31)])], minlength=3)
    assert counts.min() / counts.max() > 0.85  # about a third each, from 90:6:4
    assert torch.equal(o, epoch_order(man, "balanced", 0, 1))  # a function of (seed, epoch)
    assert sorted(epoch_order(man, "uniform", 0, 1).tolist()) == list(range(100))
    with pytest.raises(ValueError):
        TrainRecipe(schedule="step")


def test_grad_clip_bounds_the_update():
    b = synthetic_batch(16, seed=2)
    m = registry.build_model(registry.preset("x-track-ctx"))
    m.fit_normalization(b)
    before = [p.detach().clone() for p in m.parameters()]
    opt = torch.optim.SGD(m.parameters(), lr=1.0)
    train_epoch(m, opt, b, 16, torch.arange(16), grad_clip=1e-3)
    step = torch.sqrt(sum(((p.detach() - q) ** 2).sum() for p, q in zip(m.parameters(), before)))
    assert step.item() == pytest.approx(1e-3, rel=1e-3)  # SGD with lr 1 moves by the clipped norm


def test_init_starts_from_the_source_weights(tmp_path):
    """`train --init RUN`: the first batch's loss before any step equals the source run's loss on it."""
    w = tmp_path / "windows.parquet"
    _synthetic_windows(w)
    src = tmp_path / "src"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(src), "--epochs", "1", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    ft = tmp_path / "ft"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(ft), "--init", str(src), "--epochs", "1",
                            "--lr", "0.0", "--device", "cpu"])
    assert r.exit_code == 2 and "--lr" in r.stderr  # a zero learning rate is refused
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(ft), "--init", str(src), "--epochs", "1", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    cfg = json.loads((ft / "train_config.json").read_text())
    assert cfg["init"] == str(src) and cfg["train"]["model"] == "x-track-ctx" and cfg["init_checkpoint"]
    src_model = model_from_checkpoint(load_checkpoint(src / "best.pt")).eval()
    batch, _, _ = load_windows(w, "train")
    mb = batch.index(slice(0, 8))
    # a fresh fine-tuning run, stopped before its first step, is the source model
    from xtrack.pipeline.train import TrainConfig, _init_source

    _, ck, _ = _init_source(TrainConfig(init=str(src)), {"init"})
    init_model = model_from_checkpoint(ck).eval()
    with torch.no_grad():
        l_src, _ = src_model.loss(src_model(mb), mb)
        l_init, _ = init_model.loss(init_model(mb), mb)
    assert l_src.item() == l_init.item()
    for k, v in src_model.state_dict().items():  # normalisation buffers included
        assert torch.equal(v, init_model.state_dict()[k]), k
    # a different model than the source's is refused
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(tmp_path / "bad"), "--init", str(src), "--model", "x-track"])
    assert r.exit_code == 2 and "differs from the model of --init" in r.stderr


def _synthetic_windows(path: Path, n: int = 48) -> None:
    """A windows artifact from synthetic_batch (train / val / test thirds), written with the window stage's
    own column layout, so the CLI trains on it like on real windows."""
    import polars as pl

    from xtrack.pipeline import io
    from xtrack.pipeline.window import array_shapes

    b = synthetic_batch(n, seed=8)
    shapes = array_shapes(b.t_hist, b.t_fut)
    fields = {"hist_traj": schema.HIST_TRAJ, "hist_kin": schema.HIST_KIN, "hist_mask": schema.HIST_MASK,
              "slot_valid": schema.SLOT_VALID, "slot_ghost": schema.SLOT_GHOST, "grid_cell": schema.GRID_CELL,
              "fut_xy": schema.FUT_XY, "fut_kin": schema.FUT_KIN, "fut_state": schema.FUT_STATE,
              "init_state": schema.INIT_STATE, "hist_heading": schema.HIST_HEADING,
              "hist_lane_offset": schema.HIST_LANE_OFFSET, "hist_lane_known": schema.HIST_LANE_KNOWN,
              "slot_size": schema.SLOT_SIZE, "grid_hist": schema.GRID_HIST, "grid_mask": schema.GRID_MASK}
    arrays = {col: getattr(b, f).numpy() for f, col in fields.items()}
    arrays[schema.GRID_TRACK_ID] = np.full((n, schema.GRID_CELLS), -1)
    arrays[schema.SLOT_TRACK_ID] = np.where(b.slot_valid.numpy(), np.arange(schema.N_SLOTS)[None], -1)
    arrays[schema.ORIGIN_XY] = np.zeros((n, 2))
    arrays[schema.HIST_FRAMES] = np.arange(b.t_hist)[None].repeat(n, 0)
    arrays[schema.FUT_FRAMES] = np.arange(b.t_hist, b.t_hist + b.t_fut)[None].repeat(n, 0)
    arrays[schema.FUT_MASK] = np.ones((n, b.t_fut), bool)
    pl_types = {"float32": pl.Float32, "float64": pl.Float64, "bool": pl.Boolean, "int64": pl.Int64}
    cols = {
        schema.SCENARIO_ID: np.arange(n), schema.RECORDING_ID: ["syn"] * n, schema.TRACK_ID: np.arange(n),
        schema.T0_FRAME: np.full(n, b.t_hist - 1), schema.MANEUVER: [schema.KEEP_LANE] * n,
        schema.MANEUVER_IDX: np.zeros(n, dtype=np.int64), schema.SPLIT: (["train", "val", "test"] * n)[:n],
        schema.ROT_RAD: np.zeros(n), schema.Y_SIGN: np.ones(n),
    }
    df = schema.conform(pl.DataFrame(cols), schema.WINDOW_SCALARS)
    for name, (dt, _) in schema.WINDOW_ARRAYS.items():
        a = np.ascontiguousarray(arrays[name].astype(dt).reshape(n, -1))
        df = df.with_columns(pl.Series(name, a, dtype=pl.Array(pl_types[dt], a.shape[1])))
    meta = {"stage": "window", "config": {}, "recordings": {}, "inputs": {}, "t_hist": b.t_hist,
            "t_fut": b.t_fut, "dt_s": b.dt_s, "rate_hz": 1 / b.dt_s, "ghost_mode": "mask", "history_s": 3.0,
            "future_s": 5.0, "array_shapes": {k: list(v) for k, v in shapes.items()}}
    io.write_parquet(df, path, meta)


def test_weight_average_resumes_exactly_and_is_what_best_pt_holds(tmp_path):
    w = tmp_path / "windows.parquet"
    _synthetic_windows(w)
    # a constant learning rate without warm-up: a cosine schedule and the warm-up span the run's --epochs, so
    # a run started for 1 epoch and resumed to 2 follows another schedule than one started for 2 (a resume
    # after a kill keeps --epochs)
    args = ["--epochs", "2", "--ema-epochs", "1", "--device", "cpu", "--patience", "5", "--schedule", "constant",
            "--warmup-frac", "0", "--batch-size", "4"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert RUNNER.invoke(app, ["train", str(w), "--out", str(full), *args]).exit_code == 0
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(part), *args[:1], "1", *args[2:]])
    assert r.exit_code == 0, r.output
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(part), "--epochs", "2", "--resume"])
    assert r.exit_code == 0, r.output
    a = torch.load(full / "last.pt", weights_only=True)
    b = torch.load(part / "last.pt", weights_only=True)
    for key in ("state_dict", "train_state_dict", "ema"):
        for k in a[key]:
            assert torch.equal(a[key][k], b[key][k]), (key, k)
    # the averaged weights (what predict uses) differ from the raw ones the optimiser moves
    assert any(not torch.equal(a["state_dict"][k], a["train_state_dict"][k]) for k in a["state_dict"])


def test_too_few_validation_windows_train_all_epochs_and_keep_the_last(tmp_path):
    w = tmp_path / "windows.parquet"
    _synthetic_windows(w)  # 16 validation windows
    out = tmp_path / "run"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(out), "--epochs", "3", "--patience", "1",
                            "--min-val-windows", "17", "--device", "cpu", "--batch-size", "8"])
    assert r.exit_code == 0, r.output
    assert "16 val windows (< 17) are too few to pick an epoch" in r.stderr
    best = torch.load(out / "best.pt", weights_only=True)
    assert best["epoch"] == 3 and best["stop_reason"] == "epochs"  # patience 1 never stopped it
    cfg = json.loads((out / "train_config.json").read_text())["train"]
    assert cfg["min_val_windows"] == 17 and cfg["epochs"] == 3


def test_epoch_passes_and_the_order_of_a_multi_pass_epoch():
    # 313 windows (US-101's map-22 fold), batch 64: 10 passes = 49 steps < 50, 11 passes = 54 steps
    assert epoch_passes(313, 64, 50) == 11
    assert epoch_passes(4341, 64, 50) == 1 and epoch_passes(3200, 64, 50) == 1 and epoch_passes(3199, 64, 50) == 2
    assert epoch_passes(16, 64, 0) == 1 and epoch_passes(0, 64, 50) == 1
    man = torch.zeros(10, dtype=torch.long)
    o = epoch_order(man, "uniform", 0, 3, passes=3)
    assert o.shape == (30,)
    assert torch.equal(o[:10], epoch_order(man, "uniform", 0, 3))  # the first pass is the one-pass order
    for j in range(3):
        assert sorted(o[10 * j:10 * (j + 1)].tolist()) == list(range(10))  # every window once per pass
    assert not torch.equal(o[:10], o[10:20]) and torch.equal(o, epoch_order(man, "uniform", 0, 3, passes=3))


def test_min_epoch_steps_passes_a_small_split_several_times_per_epoch(tmp_path):
    w = tmp_path / "windows.parquet"
    _synthetic_windows(w)  # 16 train windows: 2 steps of 8 per pass
    args = ["--epochs", "1", "--batch-size", "8", "--device", "cpu"]
    out = tmp_path / "run"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(out), *args, "--min-epoch-steps", "5"])
    assert r.exit_code == 0, r.output
    assert "3 passes per epoch" in r.stderr  # 3 x 16 = 48 windows = 6 steps >= 5
    ck = torch.load(out / "last.pt", weights_only=True)
    assert ck["scheduler"]["last_epoch"] == 6  # optimiser steps taken
    assert json.loads((out / "train_config.json").read_text())["train"]["min_epoch_steps"] == 5
    one = tmp_path / "one"
    assert RUNNER.invoke(app, ["train", str(w), "--out", str(one), *args, "--min-epoch-steps", "0"]).exit_code == 0
    assert torch.load(one / "last.pt", weights_only=True)["scheduler"]["last_epoch"] == 2
    # a run saved before the field existed resumes with one pass per epoch (and one saved before the recipe
    # had an init, with init null, as started from random weights: it keeps training, nothing is reloaded)
    cfg_path = one / "train_config.json"
    rec = json.loads(cfg_path.read_text())
    del rec["train"]["min_epoch_steps"]
    rec["train"]["init"] = None
    rec.pop("init"), rec.pop("init_checkpoint")
    cfg_path.write_text(json.dumps(rec))
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(one), "--epochs", "2", "--resume", "--init", "pretrained"])
    assert r.exit_code == 2 and "differs from the run being resumed ('none')" in r.stderr
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(one), "--epochs", "2", "--resume"])
    assert r.exit_code == 0, r.output
    assert torch.load(one / "last.pt", weights_only=True)["scheduler"]["last_epoch"] == 4
    assert json.loads(cfg_path.read_text())["train"]["init"] == "none"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(tmp_path / "bad"), *args, "--min-epoch-steps", "-1"])
    assert r.exit_code == 2 and "--min-epoch-steps" in r.stderr

