"""The pretrained model shipped in the package (pipeline/pretrained/): loads without running code from the
file, predicts and fine-tunes on real US-101 scenes right after install, through the CLI. (The scene
committed under tests/data is shorter than one 8 s window; the scenes come from ../shared, as CI's.)"""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import torch
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io, schema
from xtrack.pipeline.checkpoint import (
    PRETRAINED_DIR,
    SHIPPED_KEYS,
    export_weights,
    load_model,
    model_from_checkpoint,
)
from xtrack.pipeline.windows import load_windows

RUNNER = CliRunner(env={"COLUMNS": "300"})
#: the issue's budget for the shipped file
MAX_BYTES = 5 * 1024 * 1024


def test_shipped_checkpoint_is_small_weights_only_and_documented():
    path = PRETRAINED_DIR / "best.pt"
    assert path.stat().st_size <= MAX_BYTES
    ck = torch.load(path, map_location="cpu", weights_only=True)
    assert set(ck) <= set(SHIPPED_KEYS) and {"state_dict", "config", "train_config"} <= set(ck)
    assert ck["config"]["arch"] == "x-track-ctx"
    tc = json.loads((PRETRAINED_DIR / "train_config.json").read_text())
    assert json.loads(json.dumps([ck["train_config"], ck["config"]])) == [tc["train"], tc["model"]]
    card = (PRETRAINED_DIR / "README.md").read_text()
    assert "bench/build_pretrained.sh" in card and "seeds 0-19" in card


def test_predict_pretrained_right_after_install(us101_windows, tmp_path):
    out = tmp_path / "pred.parquet"
    res = RUNNER.invoke(app, ["predict", "pretrained", str(us101_windows), "--out", str(out), "--split", "all"])
    assert res.exit_code == 0, res.output
    batch, _, _ = load_windows(us101_windows)
    assert batch.batch_size > 20
    pred = pl.read_parquet(out)
    assert pred.height == batch.batch_size * batch.t_fut and pred[schema.MODEL].unique().to_list() == ["pretrained"]
    xy = pred.sort(schema.TRACK_ID, schema.T0_FRAME, schema.STEP).select(schema.X_LOCAL_M, schema.Y_LOCAL_M)
    assert np.isfinite(xy.to_numpy()).all()
    # the CLI's rows are the Python API's model on the same windows
    with torch.no_grad():
        ref = load_model("pretrained")(batch).xy.double()
    got = torch.from_numpy(pl.read_parquet(out).select(schema.X_LOCAL_M, schema.Y_LOCAL_M).to_numpy()
                           .reshape(batch.batch_size, batch.t_fut, 2))
    assert torch.allclose(got, ref, atol=1e-4)
    # a trained model, not the untrained CV start: its controls are not all zero
    assert pred[schema.A_LON_MPS2].abs().max() > 0.01


def test_fine_tune_from_pretrained_and_export_weights(us101_windows, tmp_path):
    run = tmp_path / "run"
    res = RUNNER.invoke(app, ["train", str(us101_windows), "--init", "pretrained", "--epochs", "1", "--out", str(run)])
    assert res.exit_code == 0, res.output
    assert json.loads((run / "train_config.json").read_text())["train"]["init"] == "pretrained"
    slim = export_weights(run, tmp_path / "slim.pt")
    assert set(slim) <= set(SHIPPED_KEYS)
    batch, _, _ = load_windows(us101_windows)
    with torch.no_grad():
        assert torch.equal(load_model(tmp_path / "slim.pt")(batch).xy, load_model(run)(batch).xy)


def test_recommended_preset_starts_from_the_shipped_weights(us101_windows, tmp_path):
    """x-track-ctx's recipe starts from the shipped model: `xtrack train` with neither --model nor --init
    fine-tunes it (with another head, --modes, its network with new heads); `--init none` and every other
    preset start from random weights."""
    from xtrack.pipeline.train import TrainConfig, _init_source

    shipped_hash = io.hash_file(PRETRAINED_DIR / "best.pt")
    cfg, ck, info = _init_source(TrainConfig(), set())
    assert cfg.init == "pretrained" and info == {"init": "pretrained", "init_checkpoint": shipped_hash}
    ref, got = load_model("pretrained").state_dict(), model_from_checkpoint(ck).state_dict()
    assert ref.keys() == got.keys() and all(torch.equal(v, got[k]) for k, v in ref.items())
    for c in (TrainConfig(init="none"), TrainConfig(model="x-track"), TrainConfig(model="x-track-ctx-gat")):
        c2, ck2, info2 = _init_source(c, set())
        assert (c2.init, ck2, info2) == ("none", None, {}), c
    # another head (--modes, as the -mm / -man presets): the shipped network with new heads
    for c in (TrainConfig(modes=6), TrainConfig(mode_kind="maneuver", modes=6)):
        c2, ck2, info2 = _init_source(c, set())
        assert c2.init == "pretrained" and ck2 is not None and info2["init_shared"] is True, c
    run, scratch = tmp_path / "run", tmp_path / "scratch"
    res = RUNNER.invoke(app, ["train", str(us101_windows), "--epochs", "1", "--out", str(run)])
    assert res.exit_code == 0, res.output
    assert "x-track-ctx: starting from the weights of --init pretrained" in res.stderr
    rec = json.loads((run / "train_config.json").read_text())
    assert rec["train"]["init"] == "pretrained" and rec["init_checkpoint"] == shipped_hash
    res = RUNNER.invoke(app, ["train", str(us101_windows), "--init", "none", "--epochs", "1", "--out", str(scratch)])
    assert res.exit_code == 0, res.output
    assert "starting from the weights" not in res.stderr
    rec = json.loads((scratch / "train_config.json").read_text())
    assert rec["train"]["init"] == "none" and "init_checkpoint" not in rec


def test_multimodal_presets_start_from_the_shipped_network_with_new_heads(us101_windows, tmp_path):
    """x-track-ctx-mm / -man's recipes start from the shipped single-mode weights: every tensor but the
    heads (control head, K modes wide; mode probabilities and scales) is the shipped one, the heads are the
    model's own initialisation (zero controls: every mode starts at constant velocity)."""
    from xtrack.pipeline.checkpoint import build
    from xtrack.pipeline.finetune import HEAD_PREFIXES, shared_init
    from xtrack.pipeline.train import TrainConfig, _init_source

    shipped = load_model("pretrained").state_dict()
    for preset in ("x-track-ctx-mm", "x-track-ctx-man"):
        cfg, ck, info = _init_source(TrainConfig(model=preset), set())
        assert cfg.model == preset and info["init"] == "pretrained" and info["init_shared"] is True
        torch.manual_seed(0)
        model = build(cfg.model_config())
        fresh = {k: v.clone() for k, v in model.state_dict().items()}
        new = shared_init(model, ck)
        assert new and all(k.startswith(HEAD_PREFIXES) for k in new)
        assert any(k.startswith("mode_head.") for k in new) and "head.weight" in new
        got = model.state_dict()
        assert all(torch.equal(got[k], shipped[k]) for k in got if k not in new)
        assert all(torch.equal(got[k], fresh[k]) for k in new)
        assert got["head.weight"].shape[0] == 2 * 6 and shipped["head.weight"].shape[0] == 2
    run = tmp_path / "mm"
    res = RUNNER.invoke(app, ["train", str(us101_windows), "--model", "x-track-ctx-mm", "--epochs", "1",
                              "--min-epoch-steps", "0", "--out", str(run)])
    assert res.exit_code == 0, res.output
    assert "encoder, interaction and decoder, with new heads" in res.stderr
    rec = json.loads((run / "train_config.json").read_text())
    assert rec["init_shared"] is True and rec["train"]["init"] == "pretrained" and rec["model"]["modes"] == 6
    # the multi-modal run predicts K modes; --init none still starts from random weights
    c2, ck2, _ = _init_source(TrainConfig(model="x-track-ctx-mm", init="none"), {"init"})
    assert ck2 is None and c2.init == "none"
