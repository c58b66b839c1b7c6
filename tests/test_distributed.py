"""Data-parallel training on the CPU (gloo): `xtrack train --nproc 2` against the single-process run, a killed
rank, --resume under DDP, and the pieces (shards, shard weights, mirror draws, bf16 autocast on the CPU).

The windows are the end-to-end fixture of test_train_predict_evaluate (synthetic tracks through the real
derive / balance / window stages: 25 train, 10 val windows). Batch 3 over 25 windows gives 8 mini-batches of
3 (shards of 2 and 1 rows) and one of 1 (rank 1's shard empty): both unequal cases of the loss weighting.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import psutil
import pytest
import torch
from test_train_predict_evaluate import build_windows
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.model import collective
from xtrack.model.kinematic import KinematicLayer
from xtrack.model.registry import build_model, preset
from xtrack.model.slstm import SLSTM
from xtrack.model.training import make_optimizer, mirror_rows, train_step
from xtrack.model.xnet import synthetic_batch
from xtrack.pipeline import io
from xtrack.pipeline.train import METRICS_FILE, RUN_FILES

MODEL = "x-track-lstm-lstm"  # no dropout: DDP and one process see the same computation
RECIPE = ["--model", MODEL, "--batch-size", "3", "--mirror-p", "0.5", "--sampling", "balanced",
          "--patience", "1000", "--device", "cpu", "--seed", "7"]
STEPS_PER_EPOCH = 9  # ceil(25 / 3)
runner = CliRunner(env={"COLUMNS": "300"})


@pytest.fixture(scope="module")
def windows(tmp_path_factory) -> Path:
    return build_windows(tmp_path_factory.mktemp("ddp"))


def _single(windows: Path, out: Path, epochs: int, recipe: list[str] = RECIPE) -> pl.DataFrame:
    """The reference: one process, one thread, same global batch."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        r = runner.invoke(app, ["train", str(windows), "--out", str(out), "--epochs", str(epochs), *recipe])
    finally:
        torch.set_num_threads(threads)
    assert r.exit_code == 0, r.output
    return pl.read_parquet(out / METRICS_FILE)


def _xtrack(*args, **kw) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "300"}
    return subprocess.Popen([sys.executable, "-m", "xtrack.cli.main", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _assert_same_curve(a: pl.DataFrame, b: pl.DataFrame) -> None:
    assert a["epoch"].to_list() == b["epoch"].to_list()
    for col in ("train_loss", "val_ade", "val_fde"):
        for x, y in zip(a[col].to_list(), b[col].to_list()):
            assert math.isclose(x, y, rel_tol=1e-5), (col, a[col].to_list(), b[col].to_list())


#: CS-LSTM: 1 step per epoch (shards of 13 and 12 rows), MSE pre-training for 5 epochs, then NLL + maneuver
#: cross-entropy: its maneuver heads sit out the first 5 epochs (DDP must find them unused, then used)
CS_LSTM = ["--model", "cs-lstm", "--batch-size", "25", "--epoch-steps", "1", "--patience", "1000", "--device", "cpu",
           "--seed", "3"]


@pytest.mark.parametrize(("recipe", "epochs"), [(RECIPE, 3), (CS_LSTM, 7)],
                         ids=[f"{MODEL}-{3 * STEPS_PER_EPOCH}-steps", "cs-lstm-loss-schedule"])
def test_two_processes_match_one_process(windows, tmp_path, recipe, epochs):
    ref = _single(windows, tmp_path / "one", epochs, recipe)
    p = _xtrack("train", windows, "--out", tmp_path / "two", "--epochs", epochs, "--nproc", 2, *recipe)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    _assert_same_curve(ref, pl.read_parquet(tmp_path / "two" / METRICS_FILE))
    # rank 0 alone reports and writes: one summary line, the run's four files, the runtime it used
    assert len(out.strip().splitlines()) == 1 and f"{epochs} epoch(s) run" in out, out
    assert sorted(f.name for f in (tmp_path / "two").iterdir()) == sorted(f.name for f in (tmp_path / "one").iterdir())
    rec = (tmp_path / "two" / "train_config.json").read_text()
    assert '"world_size": 2' in rec and '"backend": "gloo"' in rec
    assert '"runtime"' not in (tmp_path / "one" / "train_config.json").read_text()


def test_killed_rank_ends_job_and_resume_continues(windows, tmp_path):
    out = tmp_path / "run"
    p = _xtrack("train", windows, "--out", out, "--epochs", 500, "--nproc", 2, *RECIPE)
    t0 = time.monotonic()
    while not (out / "last.pt").exists():
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    workers = psutil.Process(p.pid).children(recursive=True)
    rank1 = [w for w in workers if w.environ().get("RANK") == "1"]
    assert len(rank1) == 1, [(w.pid, w.cmdline()) for w in workers]
    rank1[0].send_signal(signal.SIGKILL)
    _, err = p.communicate(timeout=60)
    assert p.returncode not in (0, None)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"rank 1 (pid {rank1[0].pid}) was killed by SIGKILL" in lines[0] and "--resume" in lines[0]
    assert not any(w.is_running() and w.status() != psutil.STATUS_ZOMBIE for w in workers)
    # rank 0 unwound cleanly: only the run's own files, no temporary checkpoint left behind
    assert sorted(f.name for f in out.iterdir()) == sorted([*RUN_FILES, io.MANIFEST])
    done = torch.load(out / "last.pt", weights_only=True)["epoch"]
    before = pl.read_parquet(out / METRICS_FILE)
    assert before.height == done >= 1

    target = done + 2
    r = _xtrack("train", windows, "--out", out, "--epochs", target, "--resume", "--nproc", 2)
    o, e = r.communicate(timeout=300)
    assert r.returncode == 0, e
    assert f"2 epoch(s) run, now at epoch {target}" in o
    after = pl.read_parquet(out / METRICS_FILE)
    assert after.head(done).equals(before)
    # the interrupted + resumed data-parallel run follows the uninterrupted single-process one
    _assert_same_curve(_single(windows, tmp_path / "one", target), after)


def test_input_error_under_nproc_is_one_line_exit_2(windows, tmp_path):
    p = _xtrack("train", windows, "--out", tmp_path / "none", "--resume", "--nproc", 2)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2, err
    assert err.strip().splitlines() == [f"error: {tmp_path / 'none'}: nothing to resume: last.pt or "
                                        "train_config.json missing"]
    assert not (tmp_path / "none").exists()
    r = runner.invoke(app, ["train", str(windows), "--out", str(tmp_path / "x"), "--nproc", "0"])
    assert r.exit_code == 2 and "--nproc: out of range: 0" in r.stderr
    r = runner.invoke(app, ["train", str(windows), "--out", str(tmp_path / "x"), "--precision", "fp8"])
    assert r.exit_code == 2 and "--precision: 'fp8'" in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(("n", "world", "parts"), [
    (3, 2, [[0, 2], [1]]),      # unequal shards
    (1, 2, [[0], []]),          # rank 1 empty
    (8, 4, [[0, 4], [1, 5], [2, 6], [3, 7]]),
])
def test_shards_cover_the_global_batch_and_weights_restore_its_mean(n, world, parts):
    got = [list(range(n))[collective.shard_rows(n, r, world)] for r in range(world)]
    assert got == parts
    # DDP averages gradients: (1 / world) * sum_r w_r * mean_r(loss) must be the global mean
    loss = torch.arange(1.0, n + 1.0, dtype=torch.float64) ** 2
    avg = sum(collective.shard_weight(len(p), n, world) * (loss[p].mean() if p else 0.0) for p in parts) / world
    assert float(avg) == pytest.approx(float(loss.mean()), rel=1e-12)
    blocks = [collective.block_rows(n, r, world) for r in range(world)]
    assert blocks[0][0] == 0 and blocks[-1][1] == n and all(a[1] == b[0] for a, b in zip(blocks, blocks[1:]))


def test_mirror_draws_are_a_function_of_the_global_mini_batch():
    rows = mirror_rows(25, 3, 0.5, (7, 2))
    assert rows.shape == (25,) and rows.dtype == torch.bool
    for k, start in enumerate(range(0, 25, 3)):  # the per-step generator of the original loop
        g = torch.Generator().manual_seed((7 * 1_000_003 + 2) * 100_003 + k)
        assert torch.equal(rows[start : start + 3], torch.rand(min(3, 25 - start), generator=g) < 0.5)
    assert not torch.equal(rows, mirror_rows(25, 3, 0.5, (7, 3)))


@pytest.mark.parametrize("name", ["x-track", "x-track-ctx", "x-track-ctx-slstm", "x-traj", "cs-lstm"])
def test_bf16_training_step_on_cpu_keeps_float32_outputs(name):
    torch.manual_seed(0)
    model = build_model(preset(name))
    b = synthetic_batch(16, seed=1)
    model.fit_normalization(b)
    opt = make_optimizer(model, "adam", 1e-3, 0.0)
    params = [p for p in model.parameters() if p.requires_grad]
    before = [p.detach().clone() for p in params]
    loss = train_step(model, opt, b, params, grad_clip=1.0, precision="bf16")
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert any(not torch.equal(p, q) for p, q in zip(params, before))
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        out = model.eval()(b)
    assert out.xy.dtype in (torch.float32, torch.bfloat16)
    if out.controls is not None:  # kinematic models: the rollout ran outside autocast, in float32
        assert out.xy.dtype == torch.float32


def test_kinematic_rollout_leaves_autocast_and_integrates_in_float32():
    u = (torch.randn(4, 25, 2) * 0.5).to(torch.bfloat16)
    init = torch.tensor([[0.0, 0.0, 30.0, 0.01]]).repeat(4, 1)
    layer = KinematicLayer()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        xy, states, controls = layer(u, init, 0.2)
    ref_xy, ref_states, _ = layer(u.float(), init, 0.2)
    assert xy.dtype == torch.float32 and torch.equal(xy, ref_xy) and torch.equal(states, ref_states)
    assert float(xy[:, -1, 0].min()) > 100.0  # 5 s at ~30 m/s: far beyond where bf16 resolves 0.1 m


def test_slstm_under_autocast_skips_the_fused_path_and_keeps_float32_state():
    torch.manual_seed(0)
    cell = SLSTM(8, 32, num_heads=4)
    x = torch.randn(SLSTM.FUSED_MIN_BATCH, 16, 8)
    with torch.no_grad():
        ref_seq, ref_last = cell(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            seq, last = cell(x)
    assert last.dtype == torch.float32  # gates promoted: h = sigmoid(o) * q in float32
    assert torch.allclose(last, ref_last, atol=0.05) and torch.allclose(seq, ref_seq, atol=0.05)
