"""STDAN and WSiP (and what they share with CS-LSTM, ``model.maneuver_parts``): configs, the six maneuver
modes in the predictions contract, STDAN's attentions and intention mapping, WSiP's social tensor, the
loss phases by hand, and train -> predict -> evaluate through the CLI. Training to below constant velocity is
checked in ``test_capacity.py``."""

from __future__ import annotations

import dataclasses
import json

import polars as pl
import pytest
import torch
import torch.nn.functional as F
from test_xtrack_ctx import RUNNER, _synthetic_windows

from xtrack.cli.main import app
from xtrack.model import cs_lstm, stdan, wsip
from xtrack.model.maneuver_parts import N_MODES, bivariate_nll, lon_maneuver
from xtrack.model.synthetic import highway_batch
from xtrack.pipeline import schema

pytestmark = pytest.mark.usefixtures("one_thread")
MODULES = {"stdan": stdan, "wsip": wsip}
PRESETS = [(name, mod) for mod in MODULES.values() for name in mod.PRESETS]


@pytest.fixture(scope="module")
def batch():
    return highway_batch(24, seed=3)


def _build(name, batch, seed=0):
    torch.manual_seed(seed)
    mod = next(m for n, m in PRESETS if n == name) if name in dict(PRESETS) else cs_lstm
    model = mod.build(mod.PRESETS[name])
    model.fit_normalization(batch)
    return model


@pytest.mark.parametrize("name,mod", PRESETS, ids=[n for n, _ in PRESETS])
def test_config_roundtrip_preset_and_recipe(name, mod):
    cfg = mod.PRESETS[name]
    assert type(cfg)(**dataclasses.asdict(cfg)) == cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.arch = "x"  # type: ignore[misc]
    with pytest.raises(ValueError):
        mod.build(dataclasses.replace(cfg, arch="nope"))
    with pytest.raises(ValueError, match="output"):
        mod.build(dataclasses.replace(cfg, output="absolute"))
    r = mod.RECIPES[name]
    assert r.grad_clip == 10.0 and r.batch_size == 128 and r.epochs * r.epoch_steps == 2000
    if mod is stdan:
        with pytest.raises(ValueError, match="intention"):
            mod.build(dataclasses.replace(cfg, intention="soft"))


@pytest.mark.parametrize("name", ["cs-lstm", "wsip", "stdan-man"])
def test_six_maneuver_modes_with_probabilities(name, batch):
    model = _build(name, batch).eval()
    with torch.no_grad():
        out = model(batch)
    B, T = batch.batch_size, batch.t_fut
    m = out.modes
    assert m.xy.shape == (B, N_MODES, T, 2) and m.prob.shape == (B, N_MODES)
    assert torch.allclose(m.prob.sum(1), torch.ones(B), atol=1e-6) and bool((m.prob > 0).all())
    assert m.lateral[0].tolist() == [0, 1, 2, 0, 1, 2] and m.braking[0].tolist() == [False] * 3 + [True] * 3
    lat, lon = out.extra["lat_prob"], out.extra["lon_prob"]
    assert torch.allclose(m.prob[:, 4], lat[:, 1] * lon[:, 1])  # mode = lon * 3 + lat
    assert torch.equal(out.xy, m.xy[torch.arange(B), m.prob.argmax(1)])
    assert bool((out.extra["traj_modes"][..., 2:4] > 0).all())
    # training decodes only the true maneuver (the references' train_flag); no modes then
    model.train()
    tr = model(batch)
    assert tr.modes is None and tr.extra["traj_modes"].shape == (B, 1, T, 5)


def test_stdan_released_config_decodes_one_trajectory_with_the_predicted_intention(batch):
    model = _build("stdan", batch).eval()
    with torch.no_grad():
        out = model(batch)
        values = model.encode(batch)
    assert out.modes is None and out.extra["traj_modes"].shape == (batch.batch_size, 1, batch.t_fut, 5)
    w = out.extra["intention"]  # (B, T_f, T_h): the decoder's weights over the history steps
    assert w.shape == (batch.batch_size, batch.t_fut, batch.t_hist)
    assert torch.allclose(w.sum(-1), torch.ones(batch.batch_size, batch.t_fut), atol=1e-6)
    # chosen by the one-hot of the predicted maneuvers: softmax over history steps of mapping . one-hot
    onehot = torch.cat([F.one_hot(out.extra["lat_prob"].argmax(1), 3), F.one_hot(out.extra["lon_prob"].argmax(1), 2)], 1)
    expect = torch.einsum("htc,bc->bth", model.mapping.detach(), onehot.float()).softmax(-1)
    assert torch.allclose(w, expect, atol=1e-6)
    assert values.shape == (batch.batch_size, batch.t_hist, model.cfg.encoder_hidden)
    short = dataclasses.replace(batch, fut_xy=batch.fut_xy[:, :10], fut_kin=batch.fut_kin[:, :10],
                                fut_state=batch.fut_state[:, :10])
    with pytest.raises(ValueError, match="10 future steps"):
        model(short)


def test_stdan_spatial_attention_is_the_projected_keys_and_values_form():
    """The state-space computation equals projecting every cell (empty ones: zero states) to keys and
    values and attending per head, scaled by sqrt(C) as the public code does."""
    torch.manual_seed(0)
    model = stdan.build(stdan.PRESETS["stdan"]).double()
    B, T, G, C = 3, 16, 39, 64
    h = torch.randn(B, T, C, dtype=torch.float64)
    cells = torch.randn(B, T, G, C, dtype=torch.float64)
    cells[:, :, 10:30] = 0.0  # empty cells
    H, d = model.cfg.heads, model.cfg.head_dim
    q = model.q_s(h).view(B, T, H, d)
    k = model.k_s(cells).view(B, T, G, H, d)
    v = model.v_s(cells).view(B, T, G, H, d)
    alpha = (torch.einsum("bthd,btghd->bthg", q, k) / C**0.5).softmax(-1)
    direct = torch.einsum("bthg,btghd->bthd", alpha, v).reshape(B, T, H * d)
    assert torch.allclose(model.spatial_attention(h, cells), direct, atol=1e-12)


def test_stdan_reads_the_grid_and_the_time_steps(batch):
    model = _build("stdan", batch).eval()
    with torch.no_grad():
        base = model(batch).xy
        g = batch.index(slice(None))
        g.grid_hist = g.grid_hist + 20.0 * g.grid_mask[..., None]  # move every grid vehicle 20 m
        assert not torch.allclose(model(g).xy, base)
        h = batch.index(slice(None))
        h.hist_traj = h.hist_traj.clone()
        h.hist_traj[:, 0, 0, 1] += 3.0  # only the target's first history sample
        assert not torch.allclose(model(h).xy, base)


def test_wsip_puts_the_target_in_the_centre_cell_and_pools_the_grid(batch):
    model = _build("wsip", batch).eval()
    with torch.no_grad():
        ctx, grid = model.encode(batch)
        tgt = model.features(batch.hist_traj[:, :1], batch.hist_mask[:, :1], batch)[:, 0]
        assert torch.allclose(grid[:, :, 6, 1], model.enc(tgt), atol=1e-6)
        assert ctx.shape == (batch.batch_size, 64 + 32)
        x = torch.randn(2, 64, 13, 3)
        assert model.soc_emb(x).shape == x.shape
        g = batch.index(slice(None))
        g.grid_hist = g.grid_hist + 20.0 * g.grid_mask[..., None]
        assert not torch.allclose(model(g).xy, model(batch).xy)


def test_loss_phases_by_hand(batch):
    """CS-LSTM / WSiP: MSE alone while pre-training; STDAN adds the maneuver cross-entropy in both phases.
    After pre-training every one is NLL + CE of the true maneuver's Gaussian."""
    lat, lon = batch.maneuver, lon_maneuver(batch)
    for name, ce_first in (("wsip", False), ("stdan-man", True), ("stdan", True)):
        model = _build(name, batch).train()
        for epoch, phase in ((0, "mse"), (model.pretrain_epochs, "nll")):
            model.set_epoch(epoch)
            out = model(batch)
            loss, parts = model.loss(out, batch)
            pred = out.extra["traj_modes"][:, 0]
            ce = F.cross_entropy(out.extra["lat_logit"], lat) + F.cross_entropy(out.extra["lon_logit"], lon)
            if phase == "mse":
                mse = ((pred[..., :2] - batch.fut_xy) ** 2).sum(-1).mean()
                expect = mse + ce if ce_first else mse
            else:
                expect = bivariate_nll(pred, batch.fut_xy).mean() + ce
            assert float(loss) == pytest.approx(float(expect), rel=1e-5), (name, phase)
            assert parts["phase_nll"] == float(phase == "nll")


@pytest.mark.parametrize("name", ["stdan", "wsip"])
def test_deterministic(name, batch):
    outs = []
    for _ in range(2):
        model = _build(name, batch, seed=4).eval()
        with torch.no_grad():
            outs.append(model(batch).xy)
    assert torch.equal(outs[0], outs[1])
    with torch.no_grad():
        assert not torch.equal(_build(name, batch, seed=5).eval()(batch).xy, outs[0])


def test_train_predict_evaluate_write_the_maneuver_modes(tmp_path):
    w = tmp_path / "windows.parquet"
    _synthetic_windows(w)
    run = tmp_path / "run"
    r = RUNNER.invoke(app, ["train", str(w), "--out", str(run), "--model", "stdan-man", "--epochs", "2",
                            "--epoch-steps", "2", "--batch-size", "8", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert json.loads((run / "train_config.json").read_text())["model"]["intention"] == "maneuver"
    pred = tmp_path / "pred.parquet"
    r = RUNNER.invoke(app, ["predict", str(run), str(w), "--out", str(pred)])
    assert r.exit_code == 0, r.output
    df = pl.read_parquet(pred)
    per = df.group_by(schema.TRACK_ID, schema.MODE).agg(pl.col(schema.MODE_PROB).first(),
                                                        pl.col(schema.MODE_MANEUVER).first())
    assert sorted(per[schema.MODE].unique().to_list()) == list(range(6))
    sums = per.group_by(schema.TRACK_ID).agg(pl.col(schema.MODE_PROB).sum())[schema.MODE_PROB]
    assert (sums - 1.0).abs().max() < 1e-6
    assert set(per[schema.MODE_MANEUVER].unique().to_list()) == set(schema.MANEUVERS)
    cv = tmp_path / "cv.parquet"
    assert RUNNER.invoke(app, ["predict", "cv", str(w), "--out", str(cv)]).exit_code == 0
    rep = tmp_path / "report"
    r = RUNNER.invoke(app, ["evaluate", str(pred), str(cv), "--windows", str(w), "--out", str(rep)])
    assert r.exit_code == 0, r.output
    models = {e["model"]: e for e in json.loads((rep / "metrics.json").read_text())["models"]}
    e = models["run"]  # scored on mode 0 (the most likely), with every mode and the maneuver probabilities
    assert e["modes"] == 6 and e["min_fde"] <= e["fde"] and "maneuver_brier" in e and models["cv"]["modes"] == 1
