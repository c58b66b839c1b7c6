"""window + windows reader: decimation, local frame, neighbour slots, ghost vs mask, social grid, round trip."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from test_derive import make_tracks, rec, write_tracks

from xtrack.pipeline import io, schema
from xtrack.pipeline.derive import derive
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.window import WindowConfig, window
from xtrack.pipeline.windows import load_windows


def write_scenarios(path: Path, rows: list[tuple], history_s=3.0, future_s=5.0) -> Path:
    """rows: (recording_id, track_id, t0_frame, t0_s, maneuver, split)."""
    df = pl.DataFrame(
        {schema.SCENARIO_ID: list(range(len(rows))),
         schema.RECORDING_ID: [r[0] for r in rows], schema.TRACK_ID: [r[1] for r in rows],
         schema.T0_FRAME: [r[2] for r in rows], schema.T0_S: [r[3] for r in rows],
         schema.MANEUVER: [r[4] for r in rows], schema.SPLIT: [r[5] for r in rows],
         schema.SPLIT_GROUP: ["g"] * len(rows)})
    meta = {"stage": "balance", "config": {"history_s": history_s, "future_s": future_s}, "recordings": {},
            "inputs": {}}
    return io.write_parquet(schema.conform(df, schema.SCENARIOS), path, meta)


def build(tmp: Path, parts, recs, scen_rows, name="w", **cfg):
    tracks = write_tracks(tmp / f"{name}_tracks.parquet", parts, recs)
    derived = tmp / f"{name}_derived.parquet"
    derive(tracks, derived)
    scen = write_scenarios(tmp / f"{name}_scen.parquet", scen_rows)
    out = tmp / f"{name}_windows.parquet"
    window(derived, scen, out, WindowConfig(**cfg))
    return out, derived, scen


def curve(t):
    """A quadratic curve (exact for the polyorder-2 SG filter), source frame, m."""
    return 5 + 20 * t + 0.4 * t**2, -3 + 0.5 * t + 0.05 * t**2


def test_same_trajectory_at_25_and_10_hz_gives_same_5hz_windows(tmp_path):
    out = {}
    for rate in (25.0, 10.0):
        f = np.arange(int(10 * rate))
        x, y = curve(f / rate)
        t0 = int(4 * rate)
        out[rate], _, _ = build(tmp_path, [make_tracks("r", 1, f, x, y, driving_dir=0.1)], [rec("r", rate)],
                                [("r", 1, t0, 4.0, schema.KEEP_LANE, "train")], name=f"r{int(rate)}")
    b25, i25, m25 = load_windows(out[25.0])
    b10, i10, m10 = load_windows(out[10.0])
    assert m25["t_hist"] == 16 and m25["t_fut"] == 25 and m25["dt_s"] == pytest.approx(0.2)
    for f in ("hist_traj", "hist_kin", "fut_xy", "fut_kin", "fut_state", "init_state"):
        np.testing.assert_allclose(getattr(b25, f).numpy(), getattr(b10, f).numpy(), atol=1e-6, err_msg=f)
    # decimation aligned at t0: history ends at t0, future starts one model step after it
    np.testing.assert_array_equal(i25[schema.FUT_FRAMES][0].to_numpy()[[0, -1]], [105, 225])
    np.testing.assert_array_equal(i10[schema.FUT_FRAMES][0].to_numpy()[[0, -1]], [42, 90])


@pytest.mark.parametrize(
    "y_up,direction",
    [(False, 0.0), (False, math.pi), (True, math.radians(30)), (True, math.radians(-120))],
    ids=["highD_dir0", "highD_dir_pi", "yup_diag30", "yup_diag-120"],
)
def test_straight_along_road_has_local_y_zero_and_increasing_x(tmp_path, y_up, direction):
    f = np.arange(250)
    s = 25.0 * f / 25
    x, y = 100 + s * math.cos(direction), 40 + s * math.sin(direction)
    out, _, _ = build(tmp_path, [make_tracks("r", 1, f, x, y, driving_dir=direction)], [rec("r", 25.0, y_up)],
                      [("r", 1, 100, 4.0, schema.KEEP_LANE, "test")])
    b, idx, _ = load_windows(out)
    ht = b.hist_traj[0, 0].numpy()
    np.testing.assert_allclose(ht[:, 1], 0.0, atol=1e-9)  # local y
    np.testing.assert_allclose(ht[:, 0], 5.0 * np.arange(16), atol=1e-4)  # 25 m/s * 0.2 s per step
    np.testing.assert_allclose(b.fut_xy[0, :, 1].numpy(), 0.0, atol=1e-9)
    np.testing.assert_allclose(b.fut_xy[0, :, 0].numpy(), 75 + 5.0 * np.arange(1, 26), atol=1e-4)
    np.testing.assert_allclose(b.init_state[0].numpy(), [75, 0, 25, 0], atol=1e-4)
    assert idx[schema.Y_SIGN][0] == (-1.0 if y_up else 1.0)


@pytest.mark.parametrize("y_up", [False, True])
def test_lateral_move_to_the_right_of_travel_is_positive_local_y(tmp_path, y_up):
    # drive along -x. Facing -x, the right of travel is +y in a y-up frame and -y in highD's y-down frame
    # (on screen both are "up", the far side of the upper carriageway).
    f = np.arange(250)
    t = f / 25
    lateral = 0.3 * t  # drift towards the right-hand side
    right = np.array([0.0, 1.0]) if y_up else np.array([0.0, -1.0])
    x = -20 * t + lateral * right[0]
    y = lateral * right[1]
    out, _, _ = build(tmp_path, [make_tracks("r", 1, f, x, y, driving_dir=math.pi)], [rec("r", 25.0, y_up)],
                      [("r", 1, 100, 4.0, schema.KEEP_LANE, "test")])
    b, _, _ = load_windows(out)
    ly = b.hist_traj[0, 0, :, 1].numpy()
    np.testing.assert_allclose(ly, 0.3 * 0.2 * np.arange(16), atol=1e-5)
    assert b.init_state[0, 3] > 0  # heading turned right of the road direction


def neighbourhood():
    """Target 1 at 20 m/s in lane 2 with preceding 2 (+30 m), left-alongside 3 (0 m, lane 1, appears at
    3.5 s), right-following 4 (-40 m, lane 3). Other slots empty. y-up source driving along +x (right of
    travel = -y)."""
    f = np.arange(250)
    t = f / 25
    nbs = {schema.PRECEDING_ID: 2, schema.LEFT_ALONGSIDE_ID: 3, schema.RIGHT_FOLLOWING_ID: 4}
    parts = [
        make_tracks("r", 1, f, 20 * t, 0.0, lane=2, neighbours=nbs),
        make_tracks("r", 2, f, 30 + 20 * t, 0.0, lane=2),
        make_tracks("r", 3, f[f >= 88], 20 * t[f >= 88], 3.5, lane=1),
        make_tracks("r", 4, f, -40 + 20 * t, -3.5, lane=3),
    ]
    return parts, [rec("r", 25.0, True)]


def test_neighbour_slots_order_masks_and_grid(tmp_path):
    parts, recs = neighbourhood()
    out, _, _ = build(tmp_path, parts, recs, [("r", 1, 100, 4.0, schema.KEEP_LANE, "train")], neighbours="mask")
    b, idx, meta = load_windows(out)
    wdf = pl.read_parquet(out)
    sid = wdf[schema.SLOT_TRACK_ID].to_numpy().reshape(9)
    np.testing.assert_array_equal(sid, [1, 2, -1, -1, 3, -1, -1, -1, 4])
    np.testing.assert_array_equal(b.slot_valid[0].numpy(), sid >= 0)
    assert not b.slot_ghost.any()
    # neighbour 3 exists from frame 88: history frames 25, 30, ..., 100 -> the last 3 samples (90, 95, 100)
    np.testing.assert_array_equal(b.hist_mask[0, 4].numpy(), np.arange(16) >= 13)
    assert b.hist_mask[0, [0, 1, 8]].all() and not b.hist_mask[0, [2, 3, 5, 6, 7]].any()
    # local offsets: preceding +30 m ahead; left alongside at local y = -3.5 (y up, so +3.5 source = left)
    np.testing.assert_allclose(b.hist_traj[0, 1, :, 0] - b.hist_traj[0, 0, :, 0], 30.0, atol=1e-6)
    np.testing.assert_allclose(b.hist_traj[0, 4, -1, 1].item(), -3.5, atol=1e-6)
    np.testing.assert_allclose(b.hist_traj[0, 8, :, 1].numpy(), 3.5, atol=1e-6)
    assert (b.hist_traj[0, 4, :13] == 0).all()
    # grid: 30 m = 98.4 ft ahead -> beyond 90 ft, outside (-1); alongside 0 ft -> row 6, col 0 -> 18;
    # right following -40 m = -131 ft -> outside; target itself is not gridded
    np.testing.assert_array_equal(b.grid_cell[0].numpy(), [-1, -1, -1, -1, 18, -1, -1, -1, -1])


def test_grid_rows_from_longitudinal_offset(tmp_path):
    f = np.arange(250)
    t = f / 25
    nbs = {schema.PRECEDING_ID: 2, schema.FOLLOWING_ID: 3, schema.RIGHT_PRECEDING_ID: 4}
    parts = [make_tracks("r", 1, f, 20 * t, 0.0, neighbours=nbs),
             make_tracks("r", 2, f, 20 * t + 80 * 0.3048, 0.0),   # +80 ft -> row round(170/15) = 11
             make_tracks("r", 3, f, 20 * t - 50 * 0.3048, 0.0),   # -50 ft -> row round(40/15) = 3
             make_tracks("r", 4, f, 20 * t + 10 * 0.3048, 3.5, lane=2)]   # +10 ft -> row 7, col 2
    out, _, _ = build(tmp_path, parts, [rec("r", 25.0, False)], [("r", 1, 100, 4.0, schema.KEEP_LANE, "val")])
    b, _, _ = load_windows(out)
    np.testing.assert_array_equal(b.grid_cell[0, :4].numpy(), [-1, 11 * 3 + 1, 3 * 3 + 1, -1])
    assert b.grid_cell[0, 6].item() == 7 * 3 + 2


def test_ghost_mode_copies_target(tmp_path):
    parts, recs = neighbourhood()
    out, _, _ = build(tmp_path, parts, recs, [("r", 1, 100, 4.0, schema.KEEP_LANE, "train")])
    b, _, meta = load_windows(out)
    assert meta["ghost_mode"] == "ghost"
    ghosts = [2, 3, 5, 6, 7]
    np.testing.assert_array_equal(b.slot_ghost[0].numpy(), np.isin(np.arange(9), ghosts))
    assert b.slot_valid[0].all()
    for s in ghosts:
        assert np.array_equal(b.hist_traj[0, s].numpy(), b.hist_traj[0, 0].numpy())
        assert np.array_equal(b.hist_kin[0, s].numpy(), b.hist_kin[0, 0].numpy())
        assert b.hist_mask[0, s].all() and b.grid_cell[0, s] == -1
    # a real neighbour with a partial history stays partial (it is not a ghost)
    np.testing.assert_array_equal(b.hist_mask[0, 4].numpy(), np.arange(16) >= 13)


def test_roundtrip_dtypes_split_filter_and_index(tmp_path):
    parts, recs = neighbourhood()
    rows = [("r", 1, 100, 4.0, schema.KEEP_LANE, "train"), ("r", 1, 105, 4.2, schema.LANE_CHANGE_LEFT, "test"),
            ("r", 2, 100, 4.0, schema.LANE_CHANGE_RIGHT, "train")]
    out, _, _ = build(tmp_path, parts, recs, rows)
    b, idx, meta = load_windows(out)
    assert b.batch_size == 3 and b.t_hist == 16 and b.t_fut == 25
    assert b.hist_traj.dtype.is_floating_point and b.maneuver.tolist() == [0, 1, 2]
    assert idx[schema.SCENARIO_ID].to_list() == [0, 1, 2]
    assert {"origin_x_m", "origin_y_m", schema.FUT_FRAMES} <= set(idx.columns)
    # origin = target centre at the first history step (frame 100 - 75 = 25 -> x = 20 m)
    assert idx["origin_x_m"][0] == pytest.approx(20.0)
    bt, it, _ = load_windows(out, split="train")
    assert bt.batch_size == 2 and it[schema.SCENARIO_ID].to_list() == [0, 2]
    np.testing.assert_array_equal(bt.hist_traj.numpy(), b.hist_traj.numpy()[[0, 2]])
    assert meta["recordings"]["r"]["y_axis_up"] is True


def test_errors(tmp_path):
    parts, recs = neighbourhood()
    tracks = write_tracks(tmp_path / "t.parquet", parts, recs)
    derived = tmp_path / "d.parquet"
    derive(tracks, derived)
    scen = write_scenarios(tmp_path / "s.parquet", [("r", 1, 100, 4.0, schema.KEEP_LANE, "train")])
    out = tmp_path / "w.parquet"
    with pytest.raises(InputError, match="speed_mps"):
        window(tracks, scen, out)  # tracks instead of derived
    with pytest.raises(InputError, match="source rate 25 Hz is not an integer multiple of the model rate 7 Hz"):
        window(derived, scen, out, WindowConfig(rate_hz=7.0))
    bad = write_scenarios(tmp_path / "s2.parquet", [("r", 9, 100, 4.0, schema.KEEP_LANE, "train")])
    with pytest.raises(InputError, match="track 9"):
        window(derived, bad, out)
    late = write_scenarios(tmp_path / "s3.parquet", [("r", 1, 240, 9.6, schema.KEEP_LANE, "train")])
    with pytest.raises(InputError, match="lacks derived rows"):
        window(derived, late, out)
    other = write_scenarios(tmp_path / "s4.parquet", [("zz", 1, 100, 4.0, schema.KEEP_LANE, "train")])
    with pytest.raises(InputError, match="zz"):
        window(derived, other, out)
    with pytest.raises(InputError, match="not a windows artifact"):
        load_windows(derived)
    assert not out.exists()


def test_social_grid_holds_every_vehicle_in_its_extent(tmp_path):
    """A hand-built scene: the 13 x 3 grid is filled from every vehicle at t0 in the target's lane or a
    lane next to it (driving its way, |offset| < 90 ft), not only from the 8 slots. highD frame (y down:
    driving along +x, +y is right of travel); lane ids 2 | 3 (target) | 4 | 5 from left to right."""
    f = np.arange(250)
    t = f / 25
    ft = 0.3048

    def car(tid, dx_ft, lane, frames=f, direction=0.0, **kw):
        tt = frames / 25
        sign = -1.0 if direction else 1.0
        x = 80 + sign * 20 * (tt - 4) + dx_ft * ft  # at t0 (t = 4 s) dx_ft ahead of the target
        return make_tracks("r", tid, frames, x, (lane - 3) * 3.5, lane=lane, driving_dir=direction, **kw)

    parts = [
        make_tracks("r", 1, f, 20 * t, 0.0, lane=3, neighbours={schema.PRECEDING_ID: 2}),
        car(2, 40, 3),      # the only slot neighbour: preceding, row round(130/15) = 9 -> cell 28
        car(3, -30, 3),     # own lane, in no slot: row 4 -> cell 13
        car(4, 75, 2),      # left lane, in no slot: row 11 -> cell 33
        car(5, -89, 4),     # right lane, just inside: row 0 -> cell 2
        car(6, 91, 4),      # right lane, just outside the 90 ft extent
        car(7, 0, 5),       # two lanes to the right: not in the grid
        car(8, 0, 2, direction=math.pi),  # left lane id, other carriageway direction: not in the grid
        car(9, 3, 2),       # left lane alongside, 3 ft from the cell centre  -> cell 18 (row 6, col 0)
        car(10, -6, 2),     # same cell, 6 ft from its centre: loses the cell to 9
        car(11, 60, 3, frames=f[f >= 60]),  # own lane, partial history: row 10 -> cell 31
    ]
    out, _, _ = build(tmp_path, parts, [rec("r", 25.0, False)], [("r", 1, 100, 4.0, schema.KEEP_LANE, "test")],
                      neighbours="mask")
    b, idx, meta = load_windows(out)
    grid_tid = np.asarray(idx[schema.GRID_TRACK_ID][0].to_list())
    expect = np.full(39, -1)
    expect[[28, 13, 33, 2, 18, 31]] = [2, 3, 4, 5, 9, 11]
    np.testing.assert_array_equal(grid_tid, expect)
    np.testing.assert_array_equal(b.grid_occupied[0].numpy(), expect >= 0)
    np.testing.assert_array_equal(b.grid_cell[0].numpy(), [-1, 28, -1, -1, -1, -1, -1, -1, -1])
    # the histories are the cell vehicles' own, in the window's local frame, masked like a slot's
    x0 = b.init_state[0, 0].item()
    np.testing.assert_allclose(b.grid_hist[0, 13, -1, 0].item() - x0, -30 * ft, atol=1e-4)
    np.testing.assert_allclose(b.grid_hist[0, 33, :, 1].numpy(), -3.5, atol=1e-5)  # left of travel
    np.testing.assert_allclose(b.grid_hist[0, 2, :, 2].numpy(), 20.0, atol=1e-3)  # speed
    assert b.grid_mask[0, [2, 13, 18, 28, 33]].all()
    np.testing.assert_array_equal(b.grid_mask[0, 31].numpy(), np.arange(16) >= 7)  # frames 60, 65, ..., 100
    assert (b.grid_hist[0, 31, :7] == 0).all() and not b.grid_mask[0, expect < 0].any()
    assert meta["array_shapes"][schema.GRID_HIST] == [39, 16, 4]


def test_mirror_swaps_grid_columns_and_lateral_sign():
    from xtrack.model.augment import MIRROR_CELLS, mirror
    from xtrack.model.xnet import synthetic_batch

    b = synthetic_batch(4, seed=2)
    g = torch.Generator().manual_seed(0)
    b.grid_hist = torch.randn(b.grid_hist.shape, generator=g)
    b.grid_mask = torch.rand(b.grid_mask.shape, generator=g) < 0.3
    m = mirror(b)
    # cell (row, col) of the mirror image is cell (row, 2 - col) of the window, with y negated
    assert MIRROR_CELLS[0] == 2 and MIRROR_CELLS[19] == 19 and MIRROR_CELLS[38] == 36
    perm = torch.tensor(MIRROR_CELLS)
    assert torch.equal(m.grid_mask, b.grid_mask[:, perm])
    assert torch.equal(m.grid_hist[..., 1], -b.grid_hist[:, perm][..., 1])
    assert torch.equal(m.grid_hist[..., [0, 2, 3]], b.grid_hist[:, perm][..., [0, 2, 3]])
    back = mirror(m)
    assert torch.equal(back.grid_hist, b.grid_hist) and torch.equal(back.grid_mask, b.grid_mask)
    assert torch.equal(back.grid_cell, b.grid_cell)
