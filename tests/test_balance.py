"""balance: candidate anchors, geometric lane-change labels, leak-free grouped splits, class balance."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
from test_derive import make_tracks, rec, write_tracks

from xtrack.pipeline import io, schema
from xtrack.pipeline.balance import BalanceConfig, balance, parse_ratio
from xtrack.pipeline.errors import InputError

RATE = 25.0


def lane_change_track(rec_id, tid, change_frame, to_left: bool, frame0=0, n=500, y_up=True, lanes=(1, 2)):
    """Straight +x drive at 20 m/s (y-up frame) with a smooth 3.5 m lateral move centred on
    ``change_frame``, where ``lane_id`` switches. ``y_up=False`` gives the same physical manoeuvre in
    highD axes on the upper carriageway (driving towards -x, y down)."""
    f = frame0 + np.arange(n)
    x = 20 * f / RATE
    side = 1.0 if to_left else -1.0  # y-up: left of +x travel is +y
    y = side * 3.5 / (1 + np.exp(-(f - change_frame) / 10.0))
    lane = np.where(f < change_frame, lanes[0], lanes[1])
    if y_up:
        return make_tracks(rec_id, tid, f, x, y, lane=lane, driving_dir=0.0)
    # highD: rotate the scene by pi and flip y (x_h = -x, y_h = y): driving along -x, left of travel = +y_h
    return make_tracks(rec_id, tid, f, 1000 - x, y, lane=lane, driving_dir=math.pi)


def scen(tmp_path, parts, recs, name="s", **cfg):
    p = write_tracks(tmp_path / f"{name}_tracks.parquet", parts, recs, stage="derive")
    out = tmp_path / f"{name}.parquet"
    meta = balance(p, out, BalanceConfig(**cfg))
    df, m = io.read_parquet(out)
    assert m == meta
    return df, meta


@pytest.mark.parametrize("to_left", [True, False], ids=["left", "right"])
def test_labels_exactly_where_the_change_is_inside_the_horizon(tmp_path, to_left):
    df, meta = scen(tmp_path, [lane_change_track("r", 1, 200, to_left)], [rec("r", RATE, True)], balance=False)
    t0 = df[schema.T0_FRAME].to_numpy()
    # full history (75 frames) + future (125 frames) inside frames 0..499, stride 5 frames
    np.testing.assert_array_equal(t0, np.arange(75, 375, 5))
    expect = np.where((t0 < 200) & (t0 + 125 >= 200),
                      schema.LANE_CHANGE_LEFT if to_left else schema.LANE_CHANGE_RIGHT, schema.KEEP_LANE)
    np.testing.assert_array_equal(df[schema.MANEUVER].to_numpy(), expect)
    assert df[schema.SCENARIO_ID].to_list() == list(range(df.height))
    assert df.columns == schema.names(schema.SCENARIOS)
    np.testing.assert_allclose(df[schema.T0_S].to_numpy(), t0 / RATE)


@pytest.mark.parametrize("to_left", [True, False])
def test_highd_axes_and_y_up_axes_give_same_labels(tmp_path, to_left):
    up, _ = scen(tmp_path, [lane_change_track("r", 1, 200, to_left)], [rec("r", RATE, True)], "up", balance=False)
    # highD numbers lanes from the top of the image: the upper carriageway's left change goes 3 -> 2
    hd, _ = scen(tmp_path, [lane_change_track("r", 1, 200, to_left, y_up=False, lanes=(3, 2) if to_left else (2, 3))],
                 [rec("r", RATE, False)], "hd", balance=False)
    assert up[schema.MANEUVER].to_list() == hd[schema.MANEUVER].to_list()
    assert (up[schema.MANEUVER] != schema.KEEP_LANE).sum() == 25


def test_gap_and_track_end_limit_candidates(tmp_path):
    f = np.r_[np.arange(0, 220), np.arange(230, 500)]  # a 10-frame gap
    part = make_tracks("r", 1, f, 20 * f / RATE, 0.0)
    df, _ = scen(tmp_path, [part], [rec("r", RATE, True)], balance=False)
    t0 = df[schema.T0_FRAME].to_numpy()
    # first run 0..219 holds no 200-frame window ending before the gap except t0 in [75, 94]
    np.testing.assert_array_equal(t0, np.r_[np.arange(75, 95, 5), np.arange(305, 375, 5)])


def synthetic_recordings(n_rec=3, n_tracks=40, seed=0, rate=10.0):
    """Many overlapping tracks (10 Hz) with random lane changes in random directions."""
    rng = np.random.default_rng(seed)
    parts, recs = [], []
    for r in range(n_rec):
        rid = f"rec{r}"
        y_up = bool(r % 2)
        recs.append(rec(rid, rate, y_up, split_group="mapA" if r == 2 else None))
        for tid in range(n_tracks):
            n = int(rng.integers(90, 400))
            f0 = int(rng.integers(0, 2400))
            f = f0 + np.arange(n)
            x = 15 * np.arange(n) / rate
            y = np.zeros(n)
            lane = np.full(n, 2)
            if rng.random() < 0.6:
                c = int(rng.integers(10, n - 10))
                d = 1 if rng.random() < 0.5 else -1  # +1 = to the right
                y = -d * 3.5 / (1 + np.exp(-(np.arange(n) - c) / 5.0)) * (1 if y_up else -1)
                lane = np.where(np.arange(n) < c, 2, 2 + d)
            parts.append(make_tracks(rid, tid, f, x, y, lane=lane, driving_dir=0.0))
    return parts, recs


def test_splits_are_leak_free_and_balanced(tmp_path):
    parts, recs = synthetic_recordings()
    df, meta = scen(tmp_path, parts, recs, segment_s=30.0, seed=3)
    assert df.height > 30
    # one split per (recording, track)
    per_track = df.group_by(schema.RECORDING_ID, schema.TRACK_ID).agg(pl.col(schema.SPLIT).n_unique())
    assert (per_track[schema.SPLIT] == 1).all()
    # windows [t0 - 3 s, t0 + 5 s] of different splits of one recording never overlap in time
    for (rid,), g in df.group_by(schema.RECORDING_ID):
        t0 = g[schema.T0_S].to_numpy()
        sp = g[schema.SPLIT].to_numpy()
        lo, hi = t0 - 3.0, t0 + 5.0
        overlap = (lo[:, None] <= hi[None, :]) & (lo[None, :] <= hi[:, None])
        assert not (overlap & (sp[:, None] != sp[None, :])).any(), rid
    # the split_group recording sits entirely in one split
    assert df.filter(pl.col(schema.RECORDING_ID) == "rec2")[schema.SPLIT].n_unique() == 1
    assert set(df.filter(pl.col(schema.RECORDING_ID) == "rec2")[schema.SPLIT_GROUP]) == {"mapA"}
    # balanced per split: equal counts over the classes present
    for s, counts in meta["counts"].items():
        present = [c for m, c in counts.items() if meta["candidates"][s][m] > 0]
        assert len(set(present)) <= 1, (s, counts)
        got = df.filter(pl.col(schema.SPLIT) == s).group_by(schema.MANEUVER).len()
        assert dict(got.iter_rows()) == {m: c for m, c in counts.items() if c}
    # deterministic for a seed
    df2, _ = scen(tmp_path, parts, recs, "again", segment_s=30.0, seed=3)
    assert df.equals(df2)


def test_split_shares_follow_the_ratio_by_candidates(tmp_path):
    parts, recs = synthetic_recordings(n_rec=2, n_tracks=80, seed=1)
    df, meta = scen(tmp_path, parts, recs, segment_s=20.0, balance=False)
    share = {s: sum(meta["candidates"][s].values()) / df.height for s in schema.SPLITS}
    assert share["train"] == pytest.approx(0.7, abs=0.08)
    assert share["val"] == pytest.approx(0.1, abs=0.08)
    assert share["test"] == pytest.approx(0.2, abs=0.08)


def test_bad_options_and_input(tmp_path):
    assert parse_ratio("70:10:20", "--split") == (70.0, 10.0, 20.0)
    with pytest.raises(InputError, match="--ratio"):
        parse_ratio("1:1", "--ratio")
    p = write_tracks(tmp_path / "t.parquet", [make_tracks("r", 1, np.arange(50), 0.0, 0.0)], [rec("r")], "derive")
    with pytest.raises(InputError, match="no track holds a full"):
        balance(p, tmp_path / "s.parquet")
    df, meta = io.read_parquet(p)
    io.write_parquet(df.drop(schema.LANE_ID), tmp_path / "bad.parquet", meta)
    with pytest.raises(InputError, match="lane_id"):
        balance(tmp_path / "bad.parquet", tmp_path / "s.parquet")
    with pytest.raises(InputError, match="whole number of frames"):
        balance(p, tmp_path / "s.parquet", BalanceConfig(stride_s=0.07))
    assert not (tmp_path / "s.parquet").exists()


def test_stratified_assignment_gives_every_split_its_share_of_the_rare_classes():
    """Group 'big' holds most keep-lane candidates; lane changes sit in small groups. Assigning by total
    count would put the lane-change groups anywhere; stratified assignment spreads them over the splits."""
    from xtrack.pipeline.balance import BalanceConfig, assign_splits

    rows = []
    rows += [("big", schema.KEEP_LANE)] * 1000
    for g in range(10):
        rows += [(f"lc{g}", schema.LANE_CHANGE_LEFT)] * 10 + [(f"lc{g}", schema.LANE_CHANGE_RIGHT)] * 10
        rows += [(f"lc{g}", schema.KEEP_LANE)] * 5
    cand = pl.DataFrame(rows, schema=[schema.SPLIT_GROUP, schema.MANEUVER], orient="row")
    out = assign_splits(cand, BalanceConfig(seed=0))
    per = out.group_by(schema.SPLIT, schema.MANEUVER).len()
    lc = {s: per.filter((pl.col(schema.SPLIT) == s) & (pl.col(schema.MANEUVER) == schema.LANE_CHANGE_LEFT))["len"].sum()
          for s in schema.SPLITS}
    # 10 lane-change groups of 10 left changes each: 7 / 1 / 2 groups for 70:10:20
    assert lc == {"train": 70, "val": 10, "test": 20}
    # every group lands in exactly one split
    assert out.group_by(schema.SPLIT_GROUP).agg(pl.col(schema.SPLIT).n_unique())[schema.SPLIT].max() == 1


def test_duplicate_scenes_of_one_map_are_counted_once():
    from xtrack.pipeline.duplicates import X0_M, Y0_M, drop_duplicate_scenes

    base = {schema.SPLIT_GROUP: ["m22"] * 3, schema.TRACK_ID: [605, 605, 605], schema.T0_FRAME: [40, 40, 40],
            X0_M: [1.0, 1.001, 7.0], Y0_M: [2.0, 2.0, 2.0], schema.RECORDING_ID: ["m22_1", "m22_3", "m22_2"]}
    out = drop_duplicate_scenes(pl.DataFrame(base))
    # m22_3 repeats m22_1 (same vehicle, frame, position to 1 cm); m22_2 is another vehicle with that id
    assert out[schema.RECORDING_ID].to_list() == ["m22_1", "m22_2"]


def test_cross_validation_folds_test_every_group_exactly_once():
    from xtrack.pipeline.balance import BalanceConfig, assign_splits

    rows = []
    for g in range(12):
        rows += [(f"g{g}", schema.KEEP_LANE)] * (5 + g) + [(f"g{g}", schema.LANE_CHANGE_LEFT)] * (g % 3)
    cand = pl.DataFrame(rows, schema=[schema.SPLIT_GROUP, schema.MANEUVER], orient="row")
    tested: list[str] = []
    for k in range(4):
        out = assign_splits(cand, BalanceConfig(folds=4, fold=k))
        by = out.group_by(schema.SPLIT).agg(pl.col(schema.SPLIT_GROUP).unique())
        groups = {s: set(v) for s, v in by.iter_rows()}
        assert set(groups) == {"train", "val", "test"}
        assert not (groups["test"] & groups["train"]) and not (groups["val"] & groups["train"])
        tested += sorted(groups["test"])
    assert sorted(tested) == sorted(f"g{g}" for g in range(12))  # each group tested once


def test_folds_option_is_validated():
    from xtrack.pipeline.balance import BalanceConfig

    with pytest.raises(InputError, match="--folds"):
        BalanceConfig(folds=2).validate()
    with pytest.raises(InputError, match="--fold must be in 0..3"):
        BalanceConfig(folds=4, fold=4).validate()


def test_all_train_keeps_every_train_candidate_and_balances_the_rest():
    from xtrack.pipeline.balance import BalanceConfig, balance_classes

    rows = [("train", schema.KEEP_LANE)] * 30 + [("train", schema.LANE_CHANGE_LEFT)] * 3 + \
           [("test", schema.KEEP_LANE)] * 20 + [("test", schema.LANE_CHANGE_LEFT)] * 4 + \
           [("test", schema.LANE_CHANGE_RIGHT)] * 5
    df = pl.DataFrame(rows, schema=[schema.SPLIT, schema.MANEUVER], orient="row")
    out = balance_classes(df, BalanceConfig(balance_train=False))
    n = {(s, m): c for s, m, c in out.group_by(schema.SPLIT, schema.MANEUVER).len().iter_rows()}
    assert n[("train", schema.KEEP_LANE)] == 30 and n[("train", schema.LANE_CHANGE_LEFT)] == 3
    assert n[("test", schema.KEEP_LANE)] == n[("test", schema.LANE_CHANGE_LEFT)] == n[("test", schema.LANE_CHANGE_RIGHT)] == 4
