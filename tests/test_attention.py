"""The attention artifact (sidecar of a predictions file) and the rollout-state columns of `xtrack predict`.

Hand-built tables for the writer/reader; the real predict stage on the windows of ``test_viz`` (two lanes
of three vehicles, so targets have real neighbours and ghost slots) with a 1-epoch X-TRACK run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from test_viz import data  # noqa: F401  (module fixture: windows, cv / xt predictions, the xt run)
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.model.kinematic import rollout
from xtrack.pipeline import attention as attn
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.predict import predict
from xtrack.pipeline.predict_config import PredictConfig
from xtrack.pipeline.window import WindowConfig, window
from xtrack.pipeline.windows import load_windows

runner = CliRunner(env={"COLUMNS": "300"})
KEYS = [schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME]


def _index(n: int) -> pl.DataFrame:
    ids = [[10 * i + s if s < 3 else -1 for s in range(schema.N_SLOTS)] for i in range(n)]
    return pl.DataFrame({schema.RECORDING_ID: ["r"] * n, schema.TRACK_ID: list(range(1, n + 1)),
                         schema.T0_FRAME: [100 + i for i in range(n)], schema.SLOT_TRACK_ID: ids})


def test_sidecar_path():
    assert attn.sidecar_path(Path("w/pred_xtrack.parquet")) == Path("w/pred_xtrack.attention.parquet")
    assert attn.sidecar_path("p.pq") == Path("p.pq.attention.parquet")


def test_attention_frame_hand_values_and_round_trip(tmp_path):
    # 2 windows, 2 layers, 2 heads; window 0 has slots 0..2 valid, window 1 only its self loop
    S = schema.N_SLOTS
    valid = np.zeros((2, S), bool)
    valid[0, :3] = True
    valid[1, 0] = True
    a1 = np.zeros((2, S, 2))
    a1[0, :3, 0] = [0.5, 0.3, 0.2]
    a1[0, :3, 1] = [0.1, 0.1, 0.8]
    a1[0, 5, :] = 0.25  # an invalid slot: written as 0
    a1[1, 0, :] = 1.0
    a2 = a1[:, :, ::-1].copy()  # layer 2: heads swapped
    df = attn.attention_frame(_index(2), [a1, a2], valid, "m")
    assert df.columns == schema.names(schema.ATTENTION) and df.height == 2 * 2 * 2 * S
    row = df.filter((pl.col(schema.TRACK_ID) == 1) & (pl.col(schema.LAYER) == 2) & (pl.col(schema.HEAD) == 0))
    assert row[schema.SLOT].to_list() == list(range(S))
    assert row[schema.WEIGHT].to_list()[:3] == [0.1, 0.1, 0.8]
    assert row[schema.SLOT_TRACK_ID].to_list() == [0, 1, 2] + [-1] * (S - 3)
    assert df.filter(pl.col(schema.SLOT) == 5)[schema.WEIGHT].to_list() == [0.0] * 8
    # window-major, then layer, head, slot
    first = df.head(S + 1)
    assert first[schema.LAYER].to_list() == [1] * (S + 1) and first[schema.HEAD].to_list() == [0] * S + [1]
    sums = df.group_by(KEYS + [schema.LAYER, schema.HEAD]).agg(pl.col(schema.WEIGHT).sum())
    np.testing.assert_allclose(sums[schema.WEIGHT].to_numpy(), 1.0)

    out = tmp_path / "p.attention.parquet"
    attn.write_attention(df, out, "m", "wh", "ph", layers=2, heads=2)
    back, meta = attn.read_attention(out)
    assert back.equals(df)
    assert meta == {"stage": attn.STAGE, "model": "m", "windows": "wh", "predictions": "ph", "layers": 2,
                    "heads": 2, "slots": S}
    first_bytes = out.read_bytes()
    attn.write_attention(df, out, "m", "wh", "ph", layers=2, heads=2)
    assert out.read_bytes() == first_bytes  # deterministic


def test_read_attention_refuses_other_artifacts(tmp_path):
    p = tmp_path / "x.parquet"
    io.write_parquet(pl.DataFrame({"a": [1]}), p, {"stage": "predict"})
    with pytest.raises(InputError, match="not an attention artifact"):
        attn.read_attention(p)


def _check_sidecar(windows: Path, pred: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checks of the sidecar of ``pred`` against ``windows``; returns (weights (N, L, H, S), slot_valid
    (N, S), slot_ghost (N, S))."""
    side = attn.sidecar_path(pred)
    df, meta = attn.read_attention(side)
    _, pmeta = io.read_parquet(pred)
    assert meta["model"] == "xt" and meta["layers"] == 2 and meta["heads"] == 4
    assert meta["windows"] == io.hash_file(windows) == pmeta["windows"]
    assert meta["predictions"] == io.hash_file(pred)
    b, idx, _ = load_windows(windows)
    n = idx.height
    assert df.height == n * 2 * 4 * schema.N_SLOTS
    # slot track ids are the windows file's, per window and slot, in every (layer, head)
    ids = pl.read_parquet(windows, columns=KEYS + [schema.SLOT_TRACK_ID])
    got = df[schema.SLOT_TRACK_ID].to_numpy().reshape(n, 2 * 4, schema.N_SLOTS)
    np.testing.assert_array_equal(got, np.asarray(ids[schema.SLOT_TRACK_ID].to_list())[:, None, :].repeat(8, 1))
    first = df.filter((pl.col(schema.LAYER) == 1) & (pl.col(schema.HEAD) == 0) & (pl.col(schema.SLOT) == 0))
    assert first.select(KEYS).equals(ids.select(KEYS))
    # weights: a distribution over the valid slots of each (window, layer, head), 0 elsewhere
    weight = df[schema.WEIGHT].to_numpy().reshape(n, 2, 4, schema.N_SLOTS)
    valid = np.broadcast_to(b.slot_valid.numpy()[:, None, None, :], weight.shape)
    assert (weight[~valid] == 0).all() and (weight >= 0).all()
    np.testing.assert_allclose(weight.sum(-1), 1.0, atol=1e-6)
    return weight, b.slot_valid.numpy(), b.slot_ghost.numpy()


def test_predict_writes_attention_sidecar_ghost_slots(data):  # noqa: F811
    weight, valid, ghost = _check_sidecar(data["windows"], data["preds"][1])
    assert valid.all() and ghost.any()  # ghost mode: every slot takes part, empty ones as ghosts
    ids = np.asarray(pl.read_parquet(data["windows"], columns=[schema.SLOT_TRACK_ID])[schema.SLOT_TRACK_ID].to_list())
    assert (ids[ghost] == -1).all() and (ids[~ghost] >= 0).all()
    assert not attn.sidecar_path(data["preds"][0]).exists()  # the cv baseline has no attention


def test_predict_writes_attention_sidecar_masked_slots(data, tmp_path):  # noqa: F811
    windows = tmp_path / "windows_mask.parquet"
    window(data["derived"], data["dir"] / "scenarios.parquet", windows, WindowConfig(neighbours="mask"))
    pred = tmp_path / "xt.parquet"
    predict(windows, pred, PredictConfig(source=str(data["run"]), split="all", name="xt"))
    weight, valid, ghost = _check_sidecar(windows, pred)
    assert not ghost.any() and (~valid).any() and valid[:, 1:].any()  # masked and real neighbour slots
    assert (weight[:, :, :, 1:].sum(-1) > 0).all(axis=(1, 2))[valid[:, 1:].any(-1)].all()


def test_predict_is_deterministic_and_writes_rollout_states(data, tmp_path):  # noqa: F811
    out = tmp_path / "again.parquet"
    predict(data["windows"], out, PredictConfig(source=str(data["run"]), split="all", name="xt"))
    assert out.read_bytes() == data["preds"][1].read_bytes()
    assert attn.sidecar_path(out).read_bytes() != b""
    a, b = attn.read_attention(attn.sidecar_path(out)), attn.read_attention(attn.sidecar_path(data["preds"][1]))
    assert a[0].equals(b[0])
    df, _ = io.read_parquet(out)
    assert {schema.SPEED_MPS, schema.HEADING_LOCAL_RAD, schema.A_LON_MPS2} <= set(df.columns)
    # the states are the kinematic rollout of the written controls from each window's t0 state
    batch, idx, meta = load_windows(data["windows"])
    T = batch.t_fut
    ctrl = torch.tensor(df.select(schema.A_LON_MPS2, schema.YAW_RATE_RPS).to_numpy().reshape(-1, T, 2))
    xy, states = rollout(ctrl, batch.init_state.double(), batch.dt_s)
    got = df.select(schema.SPEED_MPS, schema.HEADING_LOCAL_RAD).to_numpy().reshape(-1, T, 2)
    np.testing.assert_allclose(got, states.numpy(), atol=1e-3)
    np.testing.assert_allclose(df.select(schema.X_LOCAL_M, schema.Y_LOCAL_M).to_numpy().reshape(-1, T, 2),
                               xy.numpy(), atol=1e-2)
    cv, _ = io.read_parquet(data["preds"][0])
    assert schema.A_LON_MPS2 in cv.columns and schema.SPEED_MPS not in cv.columns  # baselines: no states


def _predict_cli(source, windows, out):
    return runner.invoke(app, ["predict", str(source), str(windows), "--out", str(out), "--split", "all"])


def test_predict_refuses_a_foreign_file_at_the_sidecar_path(data, tmp_path):  # noqa: F811
    out = tmp_path / "pred.parquet"
    side = attn.sidecar_path(out)
    for foreign in (b"my notes, not xtrack's", None):
        if foreign is None:  # a Parquet file of another stage
            io.write_parquet(pl.DataFrame({"a": [1]}), side, {"stage": "predict"})
        else:
            side.write_bytes(foreign)
        before = side.read_bytes()
        r = _predict_cli(data["run"], data["windows"], out)
        assert r.exit_code == 2, r.output
        assert "refusing to replace it" in r.stderr and str(side) in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.output
        assert side.read_bytes() == before  # untouched
        assert not out.exists() and not list(tmp_path.glob(".*.tmp"))  # nothing written


def test_predict_refuses_a_foreign_predictions_path(data, tmp_path):  # noqa: F811
    out = tmp_path / "pred.parquet"
    io.write_parquet(pl.DataFrame({"a": [1]}), out, {"stage": "window"})
    before = out.read_bytes()
    r = _predict_cli("cv", data["windows"], out)
    assert r.exit_code == 2 and "refusing to replace it" in r.stderr, r.output
    assert out.read_bytes() == before


def test_predict_replaces_its_own_artifacts_and_drops_a_stale_sidecar(data, tmp_path):  # noqa: F811
    out = tmp_path / "pred.parquet"
    assert _predict_cli(data["run"], data["windows"], out).exit_code == 0
    assert attn.sidecar_path(out).is_file()
    # the same path predicted by a model without attention: the old sidecar would describe other predictions
    r = _predict_cli("cv", data["windows"], out)
    assert r.exit_code == 0, r.output
    assert not attn.sidecar_path(out).exists()
    assert io.read_meta(out)["model"] == "cv"


def test_a_missing_sidecar_is_an_absent_optional_input_of_a_stamp(tmp_path):
    """The viz stage of `xtrack run` lists every learned model's sidecar; one never written hashes as null,
    and its appearance changes the stamp (so viz re-runs)."""
    from xtrack.orchestrate.stamps import make_stamp

    side = tmp_path / "m.attention.parquet"
    before = make_stamp("viz", {}, {"attention:m": side})
    assert before["inputs"] == {"attention:m": None}
    side.write_bytes(b"x")
    after = make_stamp("viz", {}, {"attention:m": side})
    assert after["inputs"]["attention:m"] == io.hash_file(side) != before["inputs"]["attention:m"]
