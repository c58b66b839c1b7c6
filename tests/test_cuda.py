"""Training and inference on a CUDA GPU (skipped where there is none; `bench/gpu_check.sh` runs them).

* every preset: a training step and batched inference on the GPU agree with the CPU;
* the sLSTM's fused inference path and its general path agree on the GPU, and with the CPU;
* `xtrack train --device cuda` end to end (fp32 and bf16), its checkpoint predicts on the CPU like on the GPU;
* a torchrun job of one process (NCCL, DDP wrapper) trains exactly like the plain process;
* with two or more GPUs, `--nproc 2` follows the single-process loss curve.

``XTRACK_CUDA_TEST_DEVICE=cpu`` runs the same tests on the CPU (gloo instead of NCCL): a dry run of their
logic on machines without a GPU.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
import torch
from test_train_predict_evaluate import build_windows
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.model.registry import build_model, preset, preset_names
from xtrack.model.slstm import SLSTM
from xtrack.model.training import make_optimizer, predict_batched, set_cuda_math, train_step
from xtrack.model.xnet import synthetic_batch
from xtrack.pipeline.train import METRICS_FILE

DEVICE = os.environ.get("XTRACK_CUDA_TEST_DEVICE", "cuda")
pytestmark = pytest.mark.skipif(DEVICE == "cuda" and not torch.cuda.is_available(), reason="no CUDA GPU")
MODEL = "x-track-lstm-lstm"
runner = CliRunner(env={"COLUMNS": "300"})


@pytest.fixture(autouse=True)
def _ieee_float32():
    set_cuda_math("fp32")  # what `xtrack train` / `predict` use in fp32; TF32 would differ from the CPU by ~1e-3


@pytest.fixture(scope="module")
def windows(tmp_path_factory) -> Path:
    return build_windows(tmp_path_factory.mktemp("cuda"))


def _train(windows: Path, out: Path, *extra) -> pl.DataFrame:
    r = runner.invoke(app, ["train", str(windows), "--out", str(out), "--model", MODEL, "--epochs", "2",
                            "--batch-size", "8", "--mirror-p", "0.5", "--device", DEVICE, *map(str, extra)])
    assert r.exit_code == 0, r.output
    return pl.read_parquet(out / METRICS_FILE)


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_trains_and_predicts_on_the_gpu_like_on_the_cpu(name):
    b = synthetic_batch(64, seed=5)
    outs, losses = [], []
    for dev in ("cpu", DEVICE):
        torch.manual_seed(0)
        model = build_model(preset(name))
        model.fit_normalization(b)
        model.to(dev)
        opt = make_optimizer(model, "adam", 1e-3, 0.0)
        params = [p for p in model.parameters() if p.requires_grad]
        losses.append(float(train_step(model, opt, b.to(dev), params, grad_clip=1.0)))
        outs.append(predict_batched(model, b, dev, batch_size=24).xy)  # chunks 24 + 24 + 16, back on the CPU
    assert math.isclose(losses[0], losses[1], rel_tol=1e-3), losses
    assert outs[1].device.type == "cpu"
    assert torch.allclose(outs[0], outs[1], atol=5e-3, rtol=1e-4), float((outs[0] - outs[1]).abs().max())


@pytest.mark.parametrize("batch", [8, SLSTM.FUSED_MIN_BATCH])
def test_slstm_fused_and_general_paths_agree_on_the_gpu(batch):
    torch.manual_seed(0)
    cell = SLSTM(12, 64, num_heads=4)
    x = torch.randn(batch, 16, 12)
    with torch.no_grad():
        ref_seq, ref_last = cell(x)
        cell.to(DEVICE)
        seq, last = cell(x.to(DEVICE))  # fused path from FUSED_MIN_BATCH rows on
        with torch.enable_grad():
            gen_seq, gen_last = cell(x.to(DEVICE))  # general (training) path
    for a in (seq, gen_seq):
        assert a.device.type == DEVICE and torch.allclose(a.cpu(), ref_seq, atol=1e-5)
    assert torch.allclose(last.cpu(), gen_last.detach().cpu(), atol=1e-5)
    assert torch.allclose(last.cpu(), ref_last, atol=1e-5)


def test_train_on_the_gpu_end_to_end_then_predict_anywhere(windows, tmp_path):
    cpu = _train_cpu(windows, tmp_path / "cpu")
    gpu = _train(windows, tmp_path / "gpu")
    for col in ("train_loss", "val_ade"):
        for x, y in zip(cpu[col].to_list(), gpu[col].to_list()):
            assert math.isclose(x, y, rel_tol=1e-3), (col, cpu[col].to_list(), gpu[col].to_list())
    ck = torch.load(tmp_path / "gpu" / "last.pt", weights_only=True)  # saved on the CPU: loads anywhere
    assert all(v.device.type == "cpu" for v in ck["state_dict"].values())
    preds = {}
    for dev in ("cpu", DEVICE):
        p = tmp_path / f"pred_{dev}.parquet"
        r = runner.invoke(app, ["predict", str(tmp_path / "gpu"), str(windows), "--out", str(p), "--split", "all",
                                "--device", dev])
        assert r.exit_code == 0, r.output
        preds[dev] = pl.read_parquet(p)
    assert (preds["cpu"]["x_local_m"] - preds[DEVICE]["x_local_m"]).abs().max() < 5e-3
    bf16 = _train(windows, tmp_path / "bf16", "--precision", "bf16")
    assert all(math.isfinite(v) for v in bf16["train_loss"].to_list() + bf16["val_ade"].to_list())
    assert '"precision": "bf16"' in (tmp_path / "bf16" / "train_config.json").read_text()


def _train_cpu(windows: Path, out: Path) -> pl.DataFrame:
    r = runner.invoke(app, ["train", str(windows), "--out", str(out), "--model", MODEL, "--epochs", "2",
                            "--batch-size", "8", "--mirror-p", "0.5", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    return pl.read_parquet(out / METRICS_FILE)


def _torchrun(nproc: int, windows: Path, out: Path) -> subprocess.CompletedProcess:
    """torchrun directly (what several nodes use), one node."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(nproc),
           "-m", "xtrack.cli.main", "train", str(windows), "--out", str(out), "--model", MODEL, "--epochs", "2",
           "--batch-size", "8", "--mirror-p", "0.5", "--device", DEVICE]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_one_process_torchrun_job_trains_like_the_plain_process(windows, tmp_path):
    plain = _train(windows, tmp_path / "plain")
    r = _torchrun(1, windows, tmp_path / "job")
    assert r.returncode == 0, r.stderr
    rec = (tmp_path / "job" / "train_config.json").read_text()
    assert '"world_size": 1' in rec and f'"backend": "{"nccl" if DEVICE == "cuda" else "gloo"}"' in rec
    job = pl.read_parquet(tmp_path / "job" / METRICS_FILE)
    for col in ("train_loss", "val_ade", "val_fde"):
        for x, y in zip(plain[col].to_list(), job[col].to_list()):
            assert math.isclose(x, y, rel_tol=1e-5), (col, plain[col].to_list(), job[col].to_list())


@pytest.mark.skipif(DEVICE == "cuda" and torch.cuda.device_count() < 2, reason="needs two GPUs")
def test_two_gpus_follow_the_single_process_curve(windows, tmp_path):
    plain = _train(windows, tmp_path / "plain")
    r = _torchrun(2, windows, tmp_path / "job")
    assert r.returncode == 0, r.stderr
    job = pl.read_parquet(tmp_path / "job" / METRICS_FILE)
    for x, y in zip(plain["train_loss"].to_list(), job["train_loss"].to_list()):
        assert math.isclose(x, y, rel_tol=1e-4)
