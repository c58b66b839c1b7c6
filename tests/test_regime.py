"""Traffic-regime statistics (pipeline/regime.py) on a hand-built track set run through the real derive
stage: known headways, one lane change of known duration and lateral speed, a lane id that flickers,
known lane widths; and the two distances against scipy and hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import ks_2samp, wasserstein_distance
from test_derive import make_tracks, write_tracks

from xtrack.pipeline import io, regime, regime_compare, schema
from xtrack.pipeline.derive import derive
from xtrack.pipeline.schema import RecordingMeta

RATE = 10.0
N = 200  # 20 s per track
#: highD axes (y down), lower carriageway driving +x: two 3.5 m lanes between y = 10 and 17 (lane 1 on
#: top); +y is right of travel
MARKS = [10.0, 13.5, 17.0]
Y1 = 11.75  # lane 1's centre
VLAT = 0.625  # m/s: 0.0625 m per frame, exact in binary, so the band edges fall on frames
LC_START, LC_FRAMES = 60, 56  # the lane change: 3.5 m in 5.6 s, crossing the marking at frame 60 + 28


def meta(rec_id: str, group: str | None = None) -> RecordingMeta:
    geo = {"polylines": [], "upper_markings": [], "lower_markings": MARKS}
    return RecordingMeta(rec_id, RATE, False, "synthetic", lane_geometry=geo, split_group=group)


def lane_of(y: np.ndarray) -> np.ndarray:
    return 1 + (y >= MARKS[1]).astype(np.int32)


def scene(rec_id: str) -> list:
    f = np.arange(N)
    t = f / RATE
    leader = make_tracks(rec_id, 1, f, 100 + 20 * t, Y1)
    # 30 m behind the leader's centre: gap 30 - 4.5 = 25.5 m at 20 m/s -> 1.275 s
    follower = make_tracks(rec_id, 2, f, 70 + 20 * t, Y1, neighbours={schema.PRECEDING_ID: 1})
    y3 = Y1 + VLAT / RATE * np.clip(f - LC_START, 0, LC_FRAMES)
    changer = make_tracks(rec_id, 3, f, 20 * t - 200, y3, lane=lane_of(y3))
    # drifts onto the marking (its lane id flickers 1 -> 2 -> 1) and back: no lane change
    y4 = Y1 + 1.85 * np.sin(np.pi * np.clip(f - 50, 0, 100) / 100)
    drifter = make_tracks(rec_id, 4, f, 20 * t + 300, y4, lane=lane_of(y4))
    return [leader, follower, changer, drifter]


@pytest.fixture(scope="module")
def derived(tmp_path_factory):
    d = tmp_path_factory.mktemp("regime")
    recs = [meta("a", "g"), meta("b", "g"), meta("c")]  # b repeats a's traffic (same group): counted once
    tracks = write_tracks(d / "tracks.parquet", [p for r in recs for p in scene(r.recording_id)], recs)
    derive(tracks, d / "derived.parquet")
    return d / "derived.parquet"


def test_lane_change_headway_width_and_difficulty_of_a_hand_built_scene(derived):
    df = io.read_recording(derived, "a", regime.NEEDED)
    rec = io.read_meta(derived)["recordings"]["a"]
    assert (np.diff(df.filter(df[schema.TRACK_ID] == 4)[schema.LANE_ID].to_numpy()) != 0).sum() == 2  # flickers

    rows, dur, peak = regime.lane_change_episodes(df, RATE, regime.RegimeConfig())
    assert df[schema.TRACK_ID].to_numpy()[rows].tolist() == [3]  # one lane change; the drifter's is none
    assert df[schema.FRAME][int(rows[0])] == LC_START + 28
    # core: from 1 m before the marking (frame 72) to 1 m past it (frame 104) at 0.625 m/s
    assert dur[0] == pytest.approx(3.2)
    assert peak[0] == pytest.approx(VLAT, rel=1e-6)

    thw = regime.time_headways(df)
    tid = df[schema.TRACK_ID].to_numpy()
    assert np.allclose(thw[tid == 2], 25.5 / 20.0) and np.isnan(thw[tid != 2]).all()
    assert np.allclose(regime.lane_widths(df, rec), 3.5)

    fde, man = regime.cv_errors(df, rec, regime.RegimeConfig())
    frames = df[schema.FRAME].to_numpy()
    # anchors every 1 s from 3 s on with 5 s of future: frames 30, 40, ..., 140 of each 20 s track
    assert fde.size == 4 * 12
    t0, track = np.tile(np.arange(30, 150, 10), 4), np.repeat([1, 2, 3, 4], 12)
    lc = (track == 3) & (t0 < LC_START + 28) & (t0 + 50 >= LC_START + 28)
    assert set(man[lc]) == {schema.LANE_CHANGE_RIGHT}
    assert set(man[(track <= 3) & ~lc]) == {schema.KEEP_LANE}
    # balance labels the drifter's flicker as lane changes (right at frame 90, left at 111): it counts
    # in the difficulty, which is over balance's windows
    assert (man[track == 4] == schema.LANE_CHANGE_RIGHT).sum() == 5 and (man[track == 4] == schema.LANE_CHANGE_LEFT).sum() == 3
    assert np.abs(fde[track <= 2]).max() < 1e-6  # CV is exact on constant velocity
    # t0 = frame 40: CV keeps y = 11.75, the truth at frame 90 is 30 frames into the move
    assert fde[(track == 3) & (t0 == 40)][0] == pytest.approx(30 * VLAT / RATE, abs=1e-6)
    assert frames.size == 4 * N


def test_regime_stats_weights_and_repeated_scenes(derived):
    s = regime.regime_stats(derived)
    one = regime.regime_stats(derived, recordings=["a"])
    # b repeats a row for row in the same split group: nothing of it is counted; c (no group) is
    assert s.totals["frames"] == 2 * one.totals["frames"] == 2 * 4 * N
    assert s.totals["lane_changes"] == 2 and one.totals["lane_changes"] == 1
    speed, w = one.values["speed_mps"]
    assert speed.size == 4 * N and np.allclose(w, 1 / RATE)
    assert np.median(speed) == pytest.approx(20.0, abs=1e-6)
    km = one.totals["vehicle_km"]
    assert km == pytest.approx(4 * 20 * 20 / 1000, rel=2e-3)  # four tracks, 20 s at ~20 m/s
    # 1.5 vehicle-km stretches: the lane change (frame 88, 8.8 s in) lies in the first, 0.1 km are left
    rate, rate_w = one.values["lc_rate_per_km"]
    assert rate_w.sum() == pytest.approx(km) and rate_w[0] == pytest.approx(1.5, abs=0.01)
    assert rate.tolist() == pytest.approx([1 / rate_w[0], 0.0])
    whole = regime.regime_stats(derived, regime.RegimeConfig(lc_rate_km=10.0), recordings=["a"])
    assert whole.values["lc_rate_per_km"][0].tolist() == pytest.approx([1 / km])
    assert one.values["lc_duration_s"][0].tolist() == pytest.approx([3.2])
    assert np.allclose(one.values["thw_s"][0], 1.275) and np.allclose(one.values["lane_width_m"][0], 3.5)
    # every class present gets the same total weight (what a balanced set holds)
    fde, fw = one.values["cv_fde_m"]
    assert fde.size == one.totals["cv_windows"] == 48
    assert one.totals["cv_windows_lane_change_right"] == 10 and one.totals["cv_windows_lane_change_left"] == 3
    assert fw.sum() == pytest.approx(3.0) and fw.max() == pytest.approx(1 / 3)
    # a set against itself is at distance 0; the table names every statistic
    d = regime_compare.distances(s, one)
    assert all(v["w1"] == pytest.approx(0, abs=1e-9) and v["ks"] == pytest.approx(0, abs=1e-9) for v in d.values())
    table = regime_compare.markdown_table(one, {"twice": s}, "one")
    assert all(f"`{st.name}`" in table for st in regime.STATISTICS)


def test_stretch_rates_by_hand():
    # 4 frames of 0.5 vehicle-km each, stretches of 1 km: frames 0-1 and 2-3; one lane change at frame 2
    frame = np.repeat([0, 1, 2, 3], 2)
    rate, km = regime.stretch_rates(frame, np.full(8, 0.25), np.array([2]), 1.0)
    assert rate.tolist() == [0.0, 1.0] and km.tolist() == [1.0, 1.0]
    rate, km = regime.stretch_rates(frame, np.full(8, 0.25), np.array([2, 3]), 0.75)  # 0.5 + 1.0 + 0.5 km
    assert km.tolist() == [0.5, 1.0, 0.5] and rate.tolist() == [0.0, 1.0, 2.0]


def test_distances_against_scipy_and_by_hand():
    rng = np.random.default_rng(0)
    u, v = rng.normal(0, 1, 300), rng.normal(0.5, 2, 200)
    assert regime_compare.ks_statistic(u, v) == pytest.approx(ks_2samp(u, v).statistic)
    assert regime_compare.wasserstein(u, v) == pytest.approx(wasserstein_distance(u, v))
    # integer weights = repeated values
    a, wa = np.array([0.0, 1.0, 3.0]), np.array([2.0, 1.0, 3.0])
    b = np.array([0.5, 2.0])
    rep = np.repeat(a, wa.astype(int))
    assert regime_compare.ks_statistic(a, b, wa) == pytest.approx(ks_2samp(rep, b).statistic)
    assert regime_compare.wasserstein(a, b, wa) == pytest.approx(wasserstein_distance(rep, b))
    # point masses: W1 is their distance, KS 1; identical samples 0
    assert regime_compare.wasserstein([2.0], [5.0]) == 3.0 and regime_compare.ks_statistic([2.0], [5.0]) == 1.0
    assert regime_compare.ks_statistic(u, u) == 0.0
    assert regime_compare.weighted_quantile(a, 0.5, wa) == 1.0 and regime_compare.weighted_quantile(a, 0.6, wa) == 3.0
    assert np.isnan(regime_compare.wasserstein([], [1.0])) and np.isnan(regime_compare.ks_statistic([1.0], []))
