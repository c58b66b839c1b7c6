"""Learned baselines (CS-LSTM, Two-Channel, MHA-LSTM): shapes, output parameterisation, determinism,
masking, the social grid, losses by hand.

The fixture is ``model.synthetic.highway_batch``: a physical highway scene built in code (constant-
acceleration targets that keep their lane or are part-way through a lane change at t0, neighbours in the
eight slots, further vehicles that are only in the social grid). Training to below constant velocity is
checked for every learned preset in ``test_capacity.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from xtrack.model import cs_lstm, mha_lstm, stdan, two_channel, wsip
from xtrack.model.base import TrajectoryModel
from xtrack.model.baseline_parts import anchor, encode_grid, grid_image
from xtrack.model.batch import WindowBatch
from xtrack.model.grid import assign_cells, grid_row
from xtrack.model.physics import predict_baseline
from xtrack.model.synthetic import highway_batch
from xtrack.pipeline import schema

FT = 0.3048
MODULES = {"cs-lstm": cs_lstm, "two-channel": two_channel, "mha-lstm": mha_lstm}
PRESETS = [(name, mod) for mod in MODULES.values() for name in mod.PRESETS]

pytestmark = pytest.mark.usefixtures("one_thread")


def _build(name: str, batch: WindowBatch, seed: int = 0) -> TrajectoryModel:
    torch.manual_seed(seed)
    mod = next(m for n, m in PRESETS if n == name)
    model = mod.build(mod.PRESETS[name])
    model.fit_normalization(batch)
    return model


@pytest.fixture(scope="module")
def batch() -> WindowBatch:
    return highway_batch(48, seed=0)


# ----------------------------------------------------------------------------------------------------
def test_fixture_is_physical(batch):
    """x advances by ~v*dt, both longitudinal classes occur, the grid holds vehicles in no slot."""
    dx = batch.hist_traj[:, 0, 1:, 0] - batch.hist_traj[:, 0, :-1, 0]
    v_mid = 0.5 * (batch.hist_traj[:, 0, 1:, 2] + batch.hist_traj[:, 0, :-1, 2])
    assert torch.allclose(dx, v_mid * batch.dt_s, rtol=0.02, atol=0.05)
    assert torch.allclose(batch.hist_traj[:, 0, 0, :2], torch.zeros(batch.batch_size, 2), atol=1e-5)
    assert torch.equal(batch.init_state[:, :2], batch.hist_traj[:, 0, -1, :2])
    lon = cs_lstm.lon_maneuver(batch)
    assert bool(lon[: batch.batch_size // 8].all()) and 0 < int(lon.sum()) < batch.batch_size
    assert set(batch.maneuver.tolist()) == {0, 1, 2}
    in_slots = int((batch.grid_cell >= 0).sum())
    assert int(batch.grid_occupied.sum()) > in_slots > 0
    b, s = torch.nonzero(batch.grid_cell >= 0, as_tuple=True)
    assert torch.equal(batch.grid_hist[b, batch.grid_cell[b, s]], batch.hist_traj[b, s])


@pytest.mark.parametrize("name,mod", PRESETS, ids=[n for n, _ in PRESETS])
def test_config_roundtrip_and_preset(name, mod):
    cfg = mod.PRESETS[name]
    d = dataclasses.asdict(cfg)
    assert type(cfg)(**d) == cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.arch = "x"  # type: ignore[misc]
    with pytest.raises(ValueError):
        mod.build(dataclasses.replace(cfg, arch="nope"))
    with pytest.raises(ValueError, match="output"):
        mod.build(dataclasses.replace(cfg, output="absolute"))
    assert name in mod.RECIPES
    assert mod.RECIPES[name].grad_clip == 10.0  # every reference clips the gradient norm at 10


def test_reference_recipes():
    r = cs_lstm.RECIPES["cs-lstm"]
    assert (r.batch_size, r.epochs, r.lr, r.optimizer, r.schedule) == (128, 8, 1e-3, "adam", "constant")
    assert cs_lstm.PRESETS["cs-lstm"].pretrain_epochs == 5 and r.patience >= r.epochs  # 5 MSE + 3 NLL, all run
    r = two_channel.RECIPES["two-channel"]
    assert (r.batch_size, r.epochs, r.lr, r.patience) == (16, 50, 1e-3, 50)
    # every learned baseline's budget is 2,000 optimiser updates (~2,010 for MHA-LSTM's 30 epochs), whatever
    # the size of its train split
    for mod in (cs_lstm, two_channel, mha_lstm, stdan, wsip):
        for name, rec in mod.RECIPES.items():
            assert 2000 <= rec.epochs * rec.epoch_steps <= 2010, name
    r = stdan.RECIPES["stdan"]
    assert (r.batch_size, r.epochs, r.lr, r.schedule, r.lr_decay) == (128, 20, 5e-4, "exponential", 0.6)
    assert stdan.PRESETS["stdan"].pretrain_epochs == 6 and wsip.PRESETS["wsip"].pretrain_epochs == 4
    assert cs_lstm.PRESETS["cs-lstm"].output == "displacement" and cs_lstm.PRESETS["cs-lstm-cv"].output == "cv"


@pytest.mark.parametrize("name", ["cs-lstm", "two-channel", "mha-lstm", "mha-lstm-cv"])
def test_output_shapes(name, batch):
    model = _build(name, batch).eval()
    with torch.no_grad():
        out = model(batch)
    B, T_f = batch.batch_size, batch.t_fut
    assert out.xy.shape == (B, T_f, 2) and out.xy.dtype == torch.float32
    assert bool(torch.isfinite(out.xy).all()) and out.controls is None
    e = out.extra
    if name == "cs-lstm":
        assert e["traj_modes"].shape == (B, 6, T_f, 5)
        assert e["lat_prob"].shape == (B, 3) and e["lon_prob"].shape == (B, 2)
        assert torch.allclose(e["mode_prob"].sum(1), torch.ones(B), atol=1e-5)
        assert bool((e["traj_modes"][..., 2:4] > 0).all()) and bool((e["traj_modes"][..., 4].abs() < 1).all())
        best = e["mode_prob"].argmax(1)
        assert torch.equal(out.xy, e["traj_modes"][torch.arange(B), best, :, :2])
        return
    if name.startswith("mha"):
        assert e["traj_modes"].shape == (B, 4, T_f, 2)
        assert torch.equal(out.xy, e["traj_modes"][torch.arange(B), e["mode_prob"].argmax(1)])
    for att in out.attention:
        assert att.shape[:2] == (B, schema.N_SLOTS)
        assert float(att[~batch.slot_valid].abs().max()) == 0.0
        if name.startswith("two"):  # GAT: sums to 1 over the target's slots
            assert torch.allclose(att.sum(1), torch.ones(B, att.shape[2]), atol=1e-5)
        else:  # over the grid: the slots hold at most all of it
            assert bool((att.sum(1) <= 1 + 1e-5).all())
    loss, parts = model.loss(out, batch)
    assert loss.ndim == 0 and bool(torch.isfinite(loss))
    assert all(isinstance(v, float) for v in parts.values())


@pytest.mark.parametrize("output", ["displacement", "cv"])
def test_untrained_output_starts_at_the_fitted_motion(output, batch):
    """A zero linear output is exactly the anchor (t0 position, or constant velocity) plus the fitted
    mean velocity: the untrained models start at a sensible scale, not from tens of metres of noise."""
    model = cs_lstm.build(dataclasses.replace(cs_lstm.PRESETS["cs-lstm"], output=output))
    model.fit_normalization(batch)
    t = batch.dt_s * torch.arange(1, batch.t_fut + 1)
    r = (batch.fut_xy - anchor(batch, output)) / t[None, :, None]
    assert torch.allclose(model.out_mean, r.reshape(-1, 2).mean(0), atol=1e-5)
    zero = torch.zeros(batch.batch_size, batch.t_fut, 2)
    expect = anchor(batch, output) + t[None, :, None] * model.out_mean
    assert torch.allclose(model.positions(zero, batch), expect, atol=1e-5)
    if output == "cv":  # the anchor is constant velocity itself
        assert torch.allclose(anchor(batch, "cv"), predict_baseline("cv", batch).xy, atol=1e-4)
    # one unit of output is t * std metres at step k
    one = torch.ones_like(zero)
    assert torch.allclose(model.positions(one, batch) - expect, t[None, :, None] * model.out_std, atol=1e-5)


@pytest.mark.parametrize("name", ["cs-lstm", "two-channel-cv", "mha-lstm"])
def test_deterministic(name, batch):
    """Same seed -> identical outputs, and identical losses after a few Adam steps."""
    runs = []
    for _ in range(2):
        model = _build(name, batch, seed=7)
        model.eval()
        with torch.no_grad():
            xy0 = model(batch).xy
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        model.train()
        losses = []
        for _ in range(2):
            opt.zero_grad()
            loss, _ = model.loss(model(batch), batch)
            loss.backward()
            opt.step()
            losses.append(float(loss))
        runs.append((xy0, losses))
    assert torch.equal(runs[0][0], runs[1][0]) and runs[0][1] == runs[1][1]
    other = _build(name, batch, seed=8).eval()
    with torch.no_grad():
        assert not torch.equal(other(batch).xy, runs[0][0])


def _noise(t: torch.Tensor, where: torch.Tensor, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w = where.reshape(*where.shape, *([1] * (t.dim() - where.dim())))
    return torch.where(w, 30.0 * torch.randn(t.shape, generator=g), t)


def test_two_channel_ignores_invalid_and_ghost_slots(batch):
    model = _build("two-channel", batch).eval()
    b = batch.index(slice(None))
    b.slot_ghost = batch.slot_valid & (torch.arange(9) == 2)  # the following slot becomes a ghost
    drop = ~batch.slot_valid | b.slot_ghost
    assert int(drop.sum()) > 50
    changed = b.index(slice(None))
    changed.hist_traj = _noise(b.hist_traj, drop)
    with torch.no_grad():
        assert torch.allclose(model(b).xy, model(changed).xy, atol=1e-5, rtol=0)
        nb = batch.slot_valid & ~b.slot_ghost & (torch.arange(9) > 0)
        moved = b.index(slice(None))
        moved.hist_traj = _noise(b.hist_traj, nb)
        assert float((model(moved).xy - model(b).xy).abs().max()) > 1e-3


@pytest.mark.parametrize("name", ["cs-lstm", "mha-lstm"])
def test_grid_models_read_the_grid_not_the_slots(name, batch):
    """CS-LSTM and MHA-LSTM see their neighbours through the social grid only: the neighbour slots and
    empty cells have no effect, occupied cells (slot vehicles or not) do."""
    model = _build(name, batch).eval()
    nb = torch.arange(9) > 0
    slots = batch.index(slice(None))
    slots.hist_traj = _noise(batch.hist_traj, nb.expand(batch.batch_size, -1))
    empty = batch.index(slice(None))
    empty.grid_hist = _noise(batch.grid_hist, ~batch.grid_occupied)
    only_grid = batch.grid_occupied & ~torch.zeros_like(batch.grid_occupied).scatter(
        1, batch.grid_cell.clamp_min(0), batch.grid_cell >= 0)  # occupied cells whose vehicle is in no slot
    assert int(only_grid.sum()) > 10
    extra = batch.index(slice(None))
    extra.grid_hist = _noise(batch.grid_hist, only_grid)
    with torch.no_grad():
        ref = model(batch).xy
        assert torch.allclose(model(slots).xy, ref, atol=1e-5, rtol=0)
        assert torch.allclose(model(empty).xy, ref, atol=1e-5, rtol=0)
        assert float((model(extra).xy - ref).abs().max()) > 1e-3


@pytest.mark.parametrize("name", ["cs-lstm", "two-channel", "mha-lstm"])
def test_lone_target_is_finite(name):
    """No neighbour at all: the predictions stay finite (an all-masked softmax would give NaN)."""
    b = highway_batch(4, seed=2, p_valid=0.0, p_extra=0.0)
    assert not bool(b.slot_valid[:, 1:].any()) and not bool(b.grid_occupied.any())
    model = _build(name, b).eval()
    with torch.no_grad():
        out = model(b)
    assert bool(torch.isfinite(out.xy).all())
    for att in out.attention or []:
        assert torch.allclose(att[:, 0], torch.ones(4, att.shape[2]))


# ----------------------------------------------------------------------------------------------------
def test_grid_rule_hand_values():
    """Rows: round((dlon_ft + 90) / 15), halves up, |dlon| < 90 ft (the reference preprocess_data.m)."""
    dlon_ft = np.array([0.0, 7.4, 7.5, -7.4, -7.6, 30.0, 89.9, 90.0, -89.9, -90.0])
    assert grid_row(dlon_ft * FT).tolist() == [6, 6, 7, 6, 5, 8, 12, -1, 0, -1]
    # one vehicle per cell: the nearest to its centre, ties to the smaller track id
    w = np.array([0, 0, 0, 1, 1])
    row, col = np.array([6, 6, 6, 0, 0]), np.array([0, 0, 1, 2, 2])
    dlon = np.array([3.0, -6.0, 0.0, -90.0, -90.0]) * FT + np.array([0, 0, 0, 1.0, 1.0]) * FT
    tid = np.array([5, 4, 7, 9, 8])
    grid = assign_cells(w, row, col, dlon, tid, 2)
    expect = np.full((2, 39), -1)
    expect[0, 18], expect[0, 19], expect[1, 2] = 5, 7, 8
    np.testing.assert_array_equal(grid, expect)


def test_encode_grid_places_each_cell_at_its_row_and_lane():
    B, G, T, F = 2, 39, 3, 2
    x = torch.arange(B * G * T * F, dtype=torch.float32).view(B, G, T, F)
    occ = torch.zeros(B, G, dtype=torch.bool)
    occ[0, [0, 19, 38]] = True
    occ[1, 5] = True
    calls = []

    def enc(seq):  # (N, T, F) -> (N, 4): the last sample, twice
        calls.append(seq.shape[0])
        return torch.cat([seq[:, -1], seq[:, -1]], 1)

    cells = encode_grid(enc, x, occ, 4)
    assert calls == [4]  # only the occupied cells are encoded
    img = grid_image(cells)
    assert img.shape == (B, 4, 13, 3)
    expect = torch.zeros(B, 4, 13, 3)
    for b, c in zip(*torch.nonzero(occ, as_tuple=True)):
        expect[b, :, c // 3, c % 3] = torch.cat([x[b, c, -1], x[b, c, -1]])
    assert torch.equal(img, expect)


def test_lon_maneuver_rule():
    b = highway_batch(n=3)
    b.init_state[:, 2] = torch.tensor([20.0, 20.0, 0.0])
    b.fut_state[:, :, 0] = torch.tensor([15.9, 16.1, 0.0])[:, None]
    assert cs_lstm.lon_maneuver(b).tolist() == [1, 0, 0]


def test_bivariate_nll_hand_values():
    p = torch.tensor([[0.0, 0.0, 1.0, 1.0, 0.0], [1.0, 0.0, 2.0, 1.0, 0.0]])
    xy = torch.tensor([[0.0, 0.0], [3.0, 0.0]])
    log2pi = float(np.log(2 * np.pi))
    assert torch.allclose(cs_lstm.bivariate_nll(p, xy), torch.tensor([log2pi, 0.5 + float(np.log(2.0)) + log2pi]))
    mu, sx, sy, rho = torch.tensor([1.0, -2.0]), 1.5, 0.7, 0.6
    cov = torch.tensor([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    x = torch.tensor([2.0, -1.0])
    ref = -torch.distributions.MultivariateNormal(mu, cov).log_prob(x)
    assert torch.allclose(cs_lstm.bivariate_nll(torch.tensor([1.0, -2.0, sx, sy, rho]), x), ref, atol=1e-5)


def test_cs_lstm_loss_phases_and_true_mode_decoding(batch):
    """set_epoch picks MSE (pre-training) or NLL + CE; training decodes the true maneuver only (the
    reference's train_flag), evaluation all six, and both score the same true-maneuver trajectory."""
    model = _build("cs-lstm", batch)
    model.eval()
    with torch.no_grad():
        out_all = model(batch)
    model.train()
    out = model(batch)
    assert out.extra["traj_modes"].shape[1] == 1 and out_all.extra["traj_modes"].shape[1] == 6
    true = model.true_mode(batch)
    assert torch.allclose(out.extra["traj_modes"][:, 0], out_all.extra["traj_modes"][torch.arange(48), true],
                          atol=1e-5)
    model.set_epoch(4)
    loss, parts = model.loss(out, batch)
    assert set(parts) == {"mse", "phase_nll"} and parts["phase_nll"] == 0.0
    assert float(loss) == pytest.approx(parts["mse"])
    pred = out_all.extra["traj_modes"][torch.arange(48), true, :, :2]
    assert parts["mse"] == pytest.approx(float(((pred - batch.fut_xy) ** 2).sum(-1).mean()), rel=1e-4)
    model.set_epoch(5)
    loss, parts = model.loss(out, batch)
    assert parts["phase_nll"] == 1.0
    assert float(loss) == pytest.approx(parts["nll"] + parts["ce_lat"] + parts["ce_lon"], rel=1e-5)
    with torch.no_grad():
        assert model.loss(out_all, batch)[1]["nll"] == pytest.approx(parts["nll"], rel=1e-4)

    counted = cs_lstm.build(dataclasses.replace(cs_lstm.PRESETS["cs-lstm"], pretrain_steps=2))
    counted.fit_normalization(batch)
    counted.train()
    phases = [counted.loss(counted(batch), batch)[1]["phase_nll"] for _ in range(3)]
    assert phases == [0.0, 0.0, 1.0]
    with torch.no_grad():  # evaluation calls do not advance the schedule
        counted.loss(counted(batch), batch)
    assert int(counted.train_steps) == 3


def test_mha_lstm_winner_takes_all_loss(batch):
    model = _build("mha-lstm", batch).eval()
    with torch.no_grad():
        out = model(batch)
        loss, parts = model.loss(out, batch)
    err = ((out.extra["traj_modes"] - batch.fut_xy[:, None]) ** 2).sum(-1).mean(-1)  # (B, 4)
    best = err.argmin(1)
    assert parts["mse"] == pytest.approx(float(err.min(1).values.mean()), rel=1e-5)
    ce = torch.nn.functional.cross_entropy(out.extra["mode_logit"], best)
    assert float(loss) == pytest.approx(parts["mse"] + float(ce), rel=1e-5)


def test_two_channel_weighted_mse_by_hand(batch):
    model = _build("two-channel", batch).eval()
    with torch.no_grad():
        out = model(batch)
        loss, _ = model.loss(out, batch)
    e = out.xy - batch.fut_xy
    assert float(loss) == pytest.approx(float((0.5 * e[..., 0] ** 2 + 20.0 * e[..., 1] ** 2).mean()), rel=1e-5)


def test_star_edges_both_ways():
    nodes = torch.tensor([[True, True, False, True, False, False, False, False, True],
                          [True] + [False] * 8])
    assert two_channel.star_edges(nodes).tolist() == [[1, 3, 8, 0, 0, 0], [0, 0, 0, 1, 3, 8]]


# ----------------------------------------------------------------------------------------------------
def test_window_stage_grid_reaches_cs_lstm(tmp_path):
    """Real derive -> window on a hand-built highD-like scene (y down, lanes 1 | 2 (target) | 3 from left
    to right): vehicles in known cells, one of them in no slot, land in CS-LSTM's social tensor at exactly
    their (row, lane), each as its own history's encoding; every other cell is zero."""
    test_window = pytest.importorskip("test_window")
    from test_derive import make_tracks, rec

    from xtrack.pipeline.windows import load_windows

    f = np.arange(250)
    t = f / 25.0
    v = 22.0
    # track -> (slot column or None, longitudinal offset ft, lane id); expected cell in the comment
    scene = {2: (schema.PRECEDING_ID, 40.0, 2),           # row round(130/15) = 9, own lane -> 28
             3: (schema.LEFT_ALONGSIDE_ID, 3.0, 1),       # row 6, left -> 18
             4: (schema.RIGHT_FOLLOWING_ID, -89.0, 3),    # row 0, right -> 2
             5: (None, -60.0, 2),                         # in no slot: row 2, own lane -> 7
             6: (schema.RIGHT_PRECEDING_ID, 110.0, 3)}    # beyond 90 ft: a slot, not in the grid
    cells = {2: 28, 3: 18, 4: 2, 5: 7}
    nbs = {col: tid for tid, (col, _, _) in scene.items() if col}
    parts = [make_tracks("r", 1, f, v * t, 0.0, lane=2, neighbours=nbs)]
    for tid, (_, dlon_ft, lane) in scene.items():
        parts.append(make_tracks("r", tid, f, v * t + dlon_ft * FT, (lane - 2) * 3.5, lane=lane))
    out, _, _ = test_window.build(tmp_path, parts, [rec("r", 25.0, False)],
                                  [("r", 1, 100, 4.0, schema.KEEP_LANE, "train")], neighbours="mask")
    b, idx, _ = load_windows(out)
    grid_tid = idx[schema.GRID_TRACK_ID][0].to_list()
    assert {tid: grid_tid.index(tid) for tid in cells} == cells and sum(g >= 0 for g in grid_tid) == 4
    assert b.grid_cell[0].tolist() == [-1, 28, -1, -1, 18, -1, -1, -1, 2]

    model = _build("cs-lstm", b).eval()
    with torch.no_grad():
        _, grid = model.encode(b)
        x = model.features(b.grid_hist, b.grid_mask, b)
        expect = torch.zeros_like(grid)
        for c in cells.values():
            expect[0, :, c // 3, c % 3] = model.enc(x[0, c][None])[0]
    assert torch.allclose(grid, expect, atol=1e-6)
    assert int((grid.abs().sum(1) > 0).sum()) == 4
