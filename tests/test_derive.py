"""derive: Savitzky-Golay kinematics per track segment, on analytic tracks with hand-computed values.

Also home of the small canonical-TRACKS builders the other stage tests import (``make_tracks``,
``write_tracks``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from xtrack.pipeline import io, schema
from xtrack.pipeline.derive import (
    DeriveConfig,
    accel_noise_gain,
    derive,
    derive_frame,
    sg_matrices,
    window_for,
    window_samples,
)
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.frames import wrap_angle
from xtrack.pipeline.schema import RecordingMeta


def make_tracks(rec_id: str, track_id: int, frames, x, y, lane=1, driving_dir=0.0, neighbours=None,
                length=4.5, width=1.8) -> pl.DataFrame:
    """One track as a canonical TRACKS frame (t_s = frame / rate is filled by ``write_tracks``)."""
    frames = np.asarray(frames, dtype=np.int64)
    n = frames.size
    cols = {
        schema.RECORDING_ID: [rec_id] * n,
        schema.TRACK_ID: np.full(n, track_id),
        schema.FRAME: frames,
        schema.T_S: np.zeros(n),
        schema.X_M: np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)).copy(),
        schema.Y_M: np.broadcast_to(np.asarray(y, dtype=np.float64), (n,)).copy(),
        schema.VX_MPS: [None] * n, schema.VY_MPS: [None] * n, schema.AX_MPS2: [None] * n, schema.AY_MPS2: [None] * n,
        schema.LENGTH_M: np.full(n, length), schema.WIDTH_M: np.full(n, width),
        schema.VEHICLE_CLASS: ["car"] * n,
        schema.LANE_ID: np.broadcast_to(np.asarray(lane), (n,)).astype(np.int32),
        schema.DRIVING_DIR_RAD: np.broadcast_to(np.asarray(driving_dir, dtype=np.float64), (n,)).copy(),
    }
    for c in schema.NEIGHBOUR_COLUMNS:
        v = (neighbours or {}).get(c)
        cols[c] = [None] * n if v is None else np.broadcast_to(np.asarray(v), (n,)).astype(np.int64)
    return schema.conform(pl.DataFrame(cols, strict=False), schema.TRACKS)


def write_tracks(path: Path, parts: list[pl.DataFrame], recs: list[RecordingMeta], stage: str = "ingest") -> Path:
    """Write TRACKS parts with their RecordingMeta as an ingest-style tracks.parquet (``stage="derive"``: a
    hand-made derived table for balance, which reads only tracks columns)."""
    rate = {r.recording_id: r.frame_rate_hz for r in recs}
    df = pl.concat(parts).sort(schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME)
    df = df.with_columns(
        (pl.col(schema.FRAME) / pl.col(schema.RECORDING_ID).replace_strict(rate, return_dtype=pl.Float64))
        .alias(schema.T_S))
    meta = {"stage": stage, "config": {}, "recordings": {r.recording_id: r.to_json() for r in recs},
            "inputs": {}}
    return io.write_parquet(schema.conform(df, schema.TRACKS), path, meta)


def rec(rec_id="r1", rate=25.0, y_up=False, split_group=None) -> RecordingMeta:
    return RecordingMeta(rec_id, rate, y_up, "synthetic", split_group=split_group)


def run(df: pl.DataFrame, rate=25.0, **kw) -> pl.DataFrame:
    return derive_frame(df, rec(rate=rate), DeriveConfig(**kw))[0]


# ----------------------------------------------------------------------------------------------------
def test_window_samples_odd_per_rate():
    assert window_samples(0.5, 25, 2) == 13  # 12.5 samples -> the odd number 13
    assert window_samples(0.5, 10, 2) == 5
    assert window_samples(0.1, 10, 3) == 5  # minimum for polyorder 3 (>= p+2, odd)


def test_default_window_is_chosen_per_rate_from_the_noise_bound():
    cfg = DeriveConfig()
    assert window_for(10.0, cfg) == 13 and window_for(25.0, cfg) == 25  # 1.3 s and 1.0 s
    assert window_for(10.0, DeriveConfig(window_s=0.5)) == 5  # an explicit window is taken as given
    # the rule: the shortest window below the bound, so the next shorter one is above it
    for rate in (10.0, 25.0):
        w = window_for(rate, cfg)
        assert cfg.noise_ref_m * accel_noise_gain(w, 2, 1 / rate) <= cfg.max_accel_noise_mps2
        assert cfg.noise_ref_m * accel_noise_gain(w - 2, 2, 1 / rate) > cfg.max_accel_noise_mps2


@pytest.mark.parametrize("rate", [10.0, 25.0])
def test_5cm_position_noise_gives_less_than_half_a_metre_per_s2_of_a_lon_noise(rate):
    """A straight track at constant speed plus 5 cm of white noise on x and y: the derived a_lon is pure
    noise, and its spread must stay below 0.5 m/s^2 (a fixed 0.5 s window gave 2.7 m/s^2 at 10 Hz)."""
    n = int(60 * rate)
    t = np.arange(n) / rate
    rng = np.random.default_rng(7)
    x = 25.0 * t + rng.normal(0.0, 0.05, n)
    y = rng.normal(0.0, 0.05, n)
    out = run(make_tracks("r1", 1, np.arange(n), x, y), rate=rate)
    a = out[schema.A_LON_MPS2].to_numpy()
    assert np.std(a) < 0.5
    assert np.std(run(make_tracks("r1", 1, np.arange(n), x, y), rate=rate, window_s=0.5)
                  [schema.A_LON_MPS2].to_numpy()) > 0.9  # what the old fixed window did


def test_sg_centre_row_matches_scipy_savgol_coeffs():
    from scipy.signal import savgol_coeffs

    C = sg_matrices(7, 2, 0.04)
    # scipy returns coefficients for convolution (reversed order); use="dot" gives correlation order
    np.testing.assert_allclose(C[0, 3], savgol_coeffs(7, 2, use="dot"), atol=1e-12)
    np.testing.assert_allclose(C[1, 3], savgol_coeffs(7, 2, deriv=1, delta=0.04, use="dot"), atol=1e-9)


@pytest.mark.parametrize("w,polyorder,dt", [(7, 2, 0.04), (13, 2, 0.04), (13, 3, 0.1), (25, 2, 0.04), (5, 2, 1 / 30)])
def test_sg_matrices_are_scipy_savgol_coeffs_bit_for_bit(w, polyorder, dt):
    """derive computes savgol_coeffs' least squares itself (no scipy.signal import): every row of every
    derivative must be the same float64 bits, so derived tables do not change by a last digit."""
    from scipy.signal import savgol_coeffs

    C = sg_matrices(w, polyorder, dt)
    for d in range(3):
        for k in range(w):
            assert np.array_equal(C[d, k], savgol_coeffs(w, polyorder, deriv=d, delta=dt, pos=k, use="dot")), (d, k)


def test_edges_match_scipy_interp_mode():
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(1)
    x = np.cumsum(rng.normal(1.0, 0.3, 60))
    df = make_tracks("r1", 1, np.arange(60), x, 0.0)
    out = run(df, window_s=0.5)  # 13 samples at 25 Hz
    vx = out[schema.VX_MPS].to_numpy()
    ref = savgol_filter(x, 13, 2, deriv=1, delta=1 / 25, mode="interp")
    np.testing.assert_allclose(vx, ref, atol=1e-9)


def test_straight_constant_speed_has_zero_alon_and_yaw():
    t = np.arange(200) / 25
    h = 0.7  # diagonal road
    df = make_tracks("r1", 1, np.arange(200), 20 * t * math.cos(h), 20 * t * math.sin(h), driving_dir=h)
    out = run(df)
    np.testing.assert_allclose(out[schema.SPEED_MPS].to_numpy(), 20.0, atol=1e-9)
    np.testing.assert_allclose(out[schema.A_LON_MPS2].to_numpy(), 0.0, atol=1e-8)
    np.testing.assert_allclose(out[schema.YAW_RATE_RPS].to_numpy(), 0.0, atol=1e-9)
    np.testing.assert_allclose(out[schema.HEADING_RAD].to_numpy(), h, atol=1e-12)
    assert not out[schema.EXCEEDS_BOUNDS].any()


def test_circle_yaw_rate_is_v_over_r():
    v, R, rate = 20.0, 100.0, 25.0
    t = np.arange(250) / rate
    phi = v / R * t
    df = make_tracks("r1", 1, np.arange(250), R * np.sin(phi), R * (1 - np.cos(phi)))
    out = run(df, polyorder=3)
    yaw = out[schema.YAW_RATE_RPS].to_numpy()
    # interior: SG bias on a circle sampled at 0.04 s over 0.5 s is O((w*dt*v/R)^4) -> well below 1e-3
    np.testing.assert_allclose(yaw[6:-6], v / R, rtol=1e-3)
    # edges (asymmetric fit, evaluated up to 6 samples off-centre): stated tolerance 1e-2 relative
    np.testing.assert_allclose(yaw[:6], v / R, rtol=1e-2)
    np.testing.assert_allclose(yaw[-6:], v / R, rtol=1e-2)
    np.testing.assert_allclose(out[schema.A_LON_MPS2].to_numpy(), 0.0, atol=5e-3)
    np.testing.assert_allclose(out[schema.SPEED_MPS].to_numpy()[6:-6], v, rtol=1e-4)


@pytest.mark.parametrize("polyorder", [2, 3])
def test_constant_acceleration_exact(polyorder):
    t = np.arange(100) / 10
    a, v0 = 1.5, 10.0
    # y-up source driving along -x: x decreases, speed grows
    df = make_tracks("r1", 1, np.arange(100), -(v0 * t + 0.5 * a * t**2), 3.0, driving_dir=math.pi)
    out = run(df, rate=10.0, polyorder=polyorder)
    np.testing.assert_allclose(out[schema.SPEED_MPS].to_numpy(), v0 + a * t, atol=1e-8)
    np.testing.assert_allclose(out[schema.A_LON_MPS2].to_numpy(), a, atol=1e-8)
    np.testing.assert_allclose(out[schema.VX_MPS].to_numpy(), -(v0 + a * t), atol=1e-8)
    h = out[schema.HEADING_RAD].to_numpy()
    np.testing.assert_allclose(wrap_angle(h - math.pi), 0.0, atol=1e-12)
    assert (h > -math.pi).all() and (h <= math.pi).all()


def test_gap_splits_segments_and_tracks_never_mix():
    # track 1 moves at 10 m/s for frames 0..29, then a gap, then at 30 m/s for frames 40..69 (jumped ahead).
    f1 = np.r_[np.arange(30), np.arange(40, 70)]
    x1 = np.r_[10 * np.arange(30) / 25, 500 + 30 * np.arange(30) / 25]
    # track 2 at 5 m/s over the same frames right after track 1 in row order
    f2 = np.arange(60)
    x2 = 1000 + 5 * f2 / 25
    df = pl.concat([make_tracks("r1", 1, f1, x1, 0.0), make_tracks("r1", 2, f2, x2, 0.0)])
    out = run(df)
    sp = out[schema.SPEED_MPS].to_numpy()
    np.testing.assert_allclose(sp[:30], 10.0, atol=1e-9)  # no smoothing across the gap
    np.testing.assert_allclose(sp[30:60], 30.0, atol=1e-9)
    np.testing.assert_allclose(sp[60:], 5.0, atol=1e-9)  # nor across the track boundary
    np.testing.assert_allclose(out[schema.A_LON_MPS2].to_numpy(), 0.0, atol=1e-7)


def test_short_segment_lowers_window_or_nulls():
    f = np.r_[np.arange(7), np.arange(20, 23)]  # 7-sample segment (window 7 fits), 3-sample segment (null)
    t = f / 25
    df = make_tracks("r1", 1, f, 8 * t + 0.5 * 2 * t**2, 0.0)
    out = run(df)
    assert out.height == 10
    np.testing.assert_allclose(out[schema.A_LON_MPS2].to_numpy()[:7], 2.0, atol=1e-8)
    assert out[schema.SPEED_MPS][7:].is_null().all()
    assert not out[schema.EXCEEDS_BOUNDS][7:].any()


def test_standstill_holds_heading_and_zero_yaw():
    # drive north-east at 5 m/s, stop (with position jitter), drive on
    t = np.arange(150) / 25
    s = np.where(t < 2, 5 * t, np.where(t < 4, 10.0, 10 + 5 * (t - 4)))
    jitter = np.where((t > 2.5) & (t < 3.5), 0.01 * np.sin(37 * t), 0.0)
    h = math.pi / 4
    df = make_tracks("r1", 1, np.arange(150), s * math.cos(h) + jitter, s * math.sin(h) - jitter, driving_dir=h)
    out = run(df, window_s=0.5)  # a short window keeps the jitter away from the last moving samples
    sp = out[schema.SPEED_MPS].to_numpy()
    stopped = sp < 0.5
    assert stopped.sum() > 20
    np.testing.assert_allclose(out[schema.HEADING_RAD].to_numpy()[stopped], h, atol=1e-6)
    assert (out[schema.YAW_RATE_RPS].to_numpy()[stopped] == 0).all()


def test_exceeds_bounds_flags_implausible_samples():
    t = np.arange(100) / 25
    x = 20 * t
    x[50] += 2.0  # a 2 m position spike -> huge acceleration (over a 0.5 s window)
    out = run(make_tracks("r1", 1, np.arange(100), x, 0.0), window_s=0.5)
    ex = out[schema.EXCEEDS_BOUNDS].to_numpy()
    assert ex[50] and not ex[:30].any() and not ex[-30:].any()


def test_derive_file_roundtrip_and_missing_columns(tmp_path):
    t = np.arange(50) / 25
    recs = [rec("a"), rec("b", rate=10.0, y_up=True, split_group="g1")]
    p = write_tracks(tmp_path / "tracks.parquet",
                     [make_tracks("a", 1, np.arange(50), 20 * t, 0.0), make_tracks("b", 7, np.arange(50), 0.0, 2 * t)],
                     recs)
    out = tmp_path / "derived.parquet"
    report = derive(p, out)
    df, meta = io.read_parquet(out)
    assert df.columns == schema.names(schema.DERIVED)
    assert meta["stage"] == "derive" and meta["config"]["window_s"] is None
    assert meta["recordings"]["b"]["split_group"] == "g1"
    assert report["total"]["rows"] == 100
    np.testing.assert_allclose(df.filter(pl.col(schema.RECORDING_ID) == "b")[schema.SPEED_MPS].to_numpy(),
                               0.8, atol=1e-9)  # y = 0.08 m per frame at 10 Hz
    # a derived file fed back is fine, but a table without lane_id is not
    bad = tmp_path / "bad.parquet"
    io.write_parquet(df.drop(schema.LANE_ID), bad, meta)
    with pytest.raises(InputError, match="lane_id"):
        derive(bad, tmp_path / "x.parquet")
    assert not (tmp_path / "x.parquet").exists()
