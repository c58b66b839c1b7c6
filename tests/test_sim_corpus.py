"""`xtrack simulate --hours`: per-seed parameter draws, ramps, the recorded parameters and reproduction.

The draw and geometry checks run everywhere; the tests that run SUMO (short recordings, seconds each) skip
when it is not installed.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from test_simulate import RUNNER, needs_sumo

from xtrack.cli.main import app
from xtrack.pipeline import io
from xtrack.pipeline.balance import BalanceConfig, balance
from xtrack.pipeline.derive import derive
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import ingest
from xtrack.pipeline.io import read_parquet, recordings
from xtrack.pipeline.schema import LANE_ID, MANEUVER, RECORDING_ID, TRACK_ID, Y_M
from xtrack.pipeline.sim import SimConfig, read_simulation, simulate
from xtrack.pipeline.sim import run as sim_run
from xtrack.pipeline.sim.corpus import (
    BOTTLENECK_FLOW,
    BOTTLENECK_SHARE,
    LAYOUTS,
    RANGES,
    CorpusConfig,
    draw_config,
    ranges_markdown,
    simulate_corpus,
)
from xtrack.pipeline.sim.network import build_network, geometry
from xtrack.pipeline.sim.tools import find_sumo

README = Path(__file__).resolve().parents[1] / "README.md"


# ----------------------------------------------------------------------------------------------------
# Draws (no SUMO)


def test_draws_are_a_function_of_the_seed_and_stay_in_the_documented_ranges():
    cfgs = [draw_config(s, 15.0) for s in range(300)]
    assert cfgs[7] == draw_config(7, 15.0) and cfgs[7] != cfgs[8]
    applies = {"ramp_flow_veh_h": "on_ramp", "exit_share": "off_ramp", "aux_start_m": "has_aux",
               "aux_length_m": "has_aux", "drop_at_m": "drop_lanes"}  # fmt: skip
    for r in RANGES:
        sel = [c for c in cfgs if r.field not in applies or getattr(c, applies[r.field])]
        if r.field == "flow_per_lane_veh_h":  # recordings with a lane drop draw from BOTTLENECK_FLOW
            drop = np.array([c.flow_per_lane_veh_h for c in cfgs if c.drop_lanes])
            assert BOTTLENECK_FLOW[0] <= drop.min() and drop.max() <= BOTTLENECK_FLOW[1]
            sel = [c for c in cfgs if not c.drop_lanes]
        v = np.array([getattr(c, r.field) for c in sel], dtype=float)
        lo, hi, tol = r.low * r.scale, r.high * r.scale, 0.5 * 10.0**-r.digits  # values are rounded
        assert (v >= lo - tol).all() and (v <= hi + tol).all(), r.field
        assert v.max() - v.min() > 0.5 * (hi - lo), f"{r.field} does not spread over its range"
    assert {c.lanes for c in cfgs} == {2, 3, 4}
    assert {c.drop_lanes for c in cfgs} == {0, 1}
    assert abs(np.mean([c.drop_lanes for c in cfgs]) - BOTTLENECK_SHARE) < 0.08
    assert all(c.drop_at_m == SimConfig.drop_at_m for c in cfgs if not c.drop_lanes)
    assert {round(c.speed_limit_mps * 3.6) for c in cfgs} == {80, 90, 100, 110, 120, 130}
    # every layout occurs, near its probability; absent ramps carry no ramp demand
    layouts = np.array([c.location_id for c in cfgs])
    for i, (_, on, off, p) in enumerate(LAYOUTS):
        sel = [c for c in cfgs if c.location_id == i]
        assert abs(len(sel) / len(cfgs) - p) < 0.08
        assert all((c.on_ramp, c.off_ramp) == (on, off) for c in sel)
    assert all(c.ramp_flow_veh_h == 0 for c in cfgs if not c.on_ramp)
    assert all(c.exit_share == 0 for c in cfgs if not c.off_ramp)
    assert (layouts >= 0).all()
    for c in cfgs:
        c.validate()


def test_corpus_size_seeds_and_ids():
    corpus = CorpusConfig(hours=5, minutes=15, seed=100)
    cfgs = corpus.configs()
    assert corpus.recordings == 20 and corpus.digits == 2
    assert [c.seed for c in cfgs] == list(range(100, 120)) and [c.recording_id for c in cfgs] == list(
        range(1, 21)
    )
    assert all(c.frame_rate_hz == 10 and c.minutes == 15.0 for c in cfgs)
    assert (
        CorpusConfig(hours=0.5, minutes=0.25).recordings == 120
        and CorpusConfig(hours=0.5, minutes=0.25).digits == 3
    )
    assert CorpusConfig(hours=1, minutes=7).recordings == 9  # rounds up: at least the hours asked for
    with pytest.raises(InputError, match="at most 999"):
        CorpusConfig(hours=100, minutes=1).validate()


def test_readme_shows_the_draw_table():
    assert ranges_markdown() in README.read_text()


def test_config_json_round_trip_and_bad_records(tmp_path):
    cfg = draw_config(3, 1.0)
    assert SimConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg
    assert SimConfig(minutes=15).to_json() == SimConfig(minutes=15.0).to_json()  # one type per field
    with pytest.raises(InputError, match="unknown simulation setting 'lane'"):
        SimConfig.from_json({"lane": 3})
    with pytest.raises(InputError, match="expected an integer"):
        SimConfig.from_json({"lanes": 2.5})
    bad = tmp_path / "01_simulation.json"
    bad.write_text(json.dumps({"config": {}}))
    with pytest.raises(InputError, match="01_simulation.json: not an xtrack simulation record"):
        read_simulation(bad)


def test_ramp_geometry_hand_computed():
    g = geometry(SimConfig(lanes=3, on_ramp=True))
    # top margin 8; upper: aux band + 3 lanes of 3.5 m; median 4.5; lower: 3 lanes + aux band
    assert g.upper_markings == (8.0, 11.5, 15.0, 18.5, 22.0)
    assert g.lower_markings == (26.5, 30.0, 33.5, 37.0, 40.5)
    assert g.y_offset_m == 8.0 + 4 * 3.5 + 4.5


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        pytest.param(["--hours", "1", "--lanes", "3"], "--lanes", id="lanes_with_hours"),
        pytest.param(["--hours", "1", "--format", "sumo"], "highD", id="sumo_with_hours"),
        pytest.param(["--hours", "0"], "--hours", id="zero_hours"),
        pytest.param(["--workers", "2"], "--workers", id="workers_without_hours"),
        pytest.param(["--config", "missing.json"], "missing.json: not found", id="missing_config"),
        pytest.param(["--config", "x.json", "--seed", "1"], "--seed", id="config_and_seed"),
    ],
)
def test_corpus_options_exit_2_and_write_nothing(tmp_path, args, needle):
    out = tmp_path / "out"
    res = RUNNER.invoke(app, ["simulate", "--out", str(out), *args])
    assert res.exit_code == 2 and needle in res.output, res.output
    assert "Traceback" not in res.output and not out.exists()


# ----------------------------------------------------------------------------------------------------
# SUMO runs


@needs_sumo
@pytest.mark.parametrize(
    ("kw", "n_connections"),
    [
        # per carriageway: in->aux 2 + aux->out 2 + the ramp's 1
        pytest.param({"on_ramp": True}, 5, id="on_ramp"),
        pytest.param({"off_ramp": True}, 5, id="off_ramp"),
        pytest.param({"on_ramp": True, "off_ramp": True}, 6, id="weaving"),
        pytest.param({"drop_lanes": 1}, 1, id="lane_drop"),  # in->end: only the left lane continues
        pytest.param(
            {"on_ramp": True, "off_ramp": True, "drop_lanes": 1}, 7, id="weaving_and_drop"
        ),  # + out->end 1
    ],
)
def test_every_connection_joins_lanes_of_one_band(tmp_path, kw, n_connections):
    """No vehicle is moved sideways at a junction: each connection's lanes meet end to start, and ramp and
    auxiliary lanes lie in the band right of the main lanes (so a change of lane band is a lane change)."""
    cfg = SimConfig(lanes=2, **kw)
    net = ET.parse(build_network(cfg, find_sumo(), tmp_path)).getroot()
    shapes = {
        lane.get("id"): [tuple(map(float, p.split(","))) for p in lane.get("shape").split()]
        for lane in net.iter("lane")
    }
    checked = 0
    for c in net.iter("connection"):
        if c.get("from").startswith(":"):
            continue
        a = shapes[f"{c.get('from')}_{c.get('fromLane')}"][-1]
        b = shapes[f"{c.get('to')}_{c.get('toLane')}"][0]
        assert abs(a[1] - b[1]) < 1e-6, (c.attrib, a, b)  # same lateral position
        assert 0 < abs(b[0] - a[0]) < 10.0  # through a short straight internal lane
        checked += 1
    assert checked == 2 * n_connections
    # lower carriageway: main lanes centred at y = -1.75, -5.25 (SUMO y up), a ramp band at -8.75
    assert shapes["lower_in_0"][0][1] == pytest.approx(-5.25) and shapes["lower_in_1"][0][1] == pytest.approx(
        -1.75
    )
    if cfg.has_aux:
        assert shapes["lower_aux_0"][0][1] == pytest.approx(-8.75)
        # the upper carriageway mirrors it: inner border at the 4.5 m median, aux band outermost
        assert shapes["upper_aux_0"][0][1] == pytest.approx(4.5 + 8.75)
        ramp = "lower_on_0" if cfg.on_ramp else "lower_off_0"
        assert {round(p[1], 6) for p in shapes[ramp]} == {-8.75}
    if cfg.drop_lanes:  # the remaining lane is the inner one, from x = 850 m on
        assert shapes["lower_end_0"][0][1] == pytest.approx(-1.75) and "lower_end_1" not in shapes
        assert shapes["lower_end_0"][0][0] == pytest.approx(850.0, abs=5.0)


@needs_sumo
def test_on_ramp_recording_lanes_follow_the_markings_and_merges_are_lane_changes(tmp_path):
    """2 lanes + on-ramp, observed x 300-700 m of the road: the acceleration lane spans road x 400-650 m.

    Image x = road x - 300 on the lower carriageway (+x) and 700 - road x on the upper one (-x), so the
    lower aux band (lane 8) ends at image x 350 and the upper one (lane 2) at image x 50; merging from it
    is a lane change the balance stage labels left.
    """
    cfg = SimConfig(minutes=1.5, seed=1, lanes=2, on_ramp=True, flow_per_lane_veh_h=900, ramp_flow_veh_h=600,
                    frame_rate_hz=10)  # fmt: skip
    simulate(cfg, tmp_path / "sim")
    ingest([tmp_path / "sim"], "highd", tmp_path / "tracks.parquet")
    tracks, meta = read_parquet(tmp_path / "tracks.parquet")
    rec = recordings(meta)["01"]
    assert rec.frame_rate_hz == 10 and rec.attributes["simulation"]["config"] == cfg.to_json()
    marks = rec.lane_geometry["upper_markings"] + rec.lane_geometry["lower_markings"]
    assert marks == [8.0, 11.5, 15.0, 18.5, 23.0, 26.5, 30.0, 33.5]
    # every centre lies between the two markings of its lane (laneId = 1 + markings above it)
    lo = pl.col(LANE_ID).map_elements(lambda k: marks[k - 2], return_dtype=pl.Float64)
    hi = pl.col(LANE_ID).map_elements(lambda k: marks[k - 1], return_dtype=pl.Float64)
    assert tracks.select(((pl.col(Y_M) >= lo) & (pl.col(Y_M) < hi)).all()).item()
    assert set(tracks[LANE_ID].unique()) == {2, 3, 4, 6, 7, 8}  # no vehicle in the median (5)
    lower_aux = tracks.filter(pl.col(LANE_ID) == 8)["x_m"]
    upper_aux = tracks.filter(pl.col(LANE_ID) == 2)["x_m"]
    assert lower_aux.max() < 350.0 and upper_aux.min() > 50.0
    assert lower_aux.len() > 200 and upper_aux.len() > 200
    # merges: anchors on the acceleration lane labelled lane_change_left
    derive(tmp_path / "tracks.parquet", tmp_path / "derived.parquet")
    balance(tmp_path / "derived.parquet", tmp_path / "scenarios.parquet", BalanceConfig(balance=False))
    scen, _ = read_parquet(tmp_path / "scenarios.parquet")
    at_t0 = scen.join(
        tracks.select(RECORDING_ID, TRACK_ID, pl.col("frame").alias("t0_frame"), LANE_ID),
        on=[RECORDING_ID, TRACK_ID, "t0_frame"],
    )
    merges = at_t0.filter(pl.col(LANE_ID).is_in([2, 8]))
    assert merges.filter(pl.col(MANEUVER) == "lane_change_left").height >= 20
    assert merges.filter(pl.col(MANEUVER) == "lane_change_right").height == 0  # nothing right of the ramp


@needs_sumo
def test_corpus_is_independent_of_workers_and_rebuilds_from_its_record(tmp_path):
    """Two 30-s recordings (seeds 1, 2: a weaving section and an on-ramp, both before a lane drop) with 1
    and 2 workers give the same bytes; `simulate --config NN_simulation.json` rebuilds recording 1 byte for
    byte."""
    corpus = CorpusConfig(hours=1 / 60, minutes=0.5, seed=1)
    one = simulate_corpus(corpus, tmp_path / "w1")
    two = simulate_corpus(replace(corpus, workers=2), tmp_path / "w2")
    names = sorted(p.name for p in one)
    # besides the recordings, each folder holds the manifest of what simulate wrote (io.MANIFEST)
    listed = sorted(p.name for p in (tmp_path / "w1").iterdir() if p.name != io.MANIFEST)
    assert names == sorted(p.name for p in two) == listed
    assert io.read_manifest(tmp_path / "w1") == {"stage": "simulate", "files": names}
    assert len(names) == 8 and names[0].startswith("01_") and names[-1].startswith("02_")
    for n in names:
        assert (tmp_path / "w1" / n).read_bytes() == (tmp_path / "w2" / n).read_bytes(), n
    record = sim_run.simulation_path(tmp_path / "w1", 1)
    cfg = read_simulation(record)
    assert cfg == draw_config(1, 0.5, recording_id=1) and cfg.on_ramp and cfg.off_ramp and cfg.drop_lanes == 1
    assert json.loads(record.read_text())["sumo"].startswith("Eclipse SUMO")
    res = RUNNER.invoke(app, ["simulate", "--config", str(record), "--out", str(tmp_path / "again")])
    assert res.exit_code == 0, res.output
    rebuilt = sorted(p for p in (tmp_path / "again").iterdir() if p.name != io.MANIFEST)
    assert [p.name for p in rebuilt] == [n for n in names if n.startswith("01_")]
    for p in rebuilt:
        assert p.read_bytes() == (tmp_path / "w1" / p.name).read_bytes(), p.name
    # a file of the user's where a recording would go is refused before simulating anything (a folder an
    # earlier simulate wrote may be rebuilt: its manifest lists the files simulate may replace)
    (tmp_path / "w3").mkdir()
    (tmp_path / "w3" / "01_tracks.csv").write_text("mine\n")
    with pytest.raises(InputError, match="simulation folder"):
        simulate_corpus(corpus, tmp_path / "w3")
    assert (tmp_path / "w3" / "01_tracks.csv").read_text() == "mine\n"


def test_observation_noise_scale_spectrum_and_determinism():
    """Each vehicle's position noise: the configured std along / across the road, low-pass (correlated
    over a tenth of a second, not beyond a few seconds), the same for the same seed, independent between
    vehicles, none at a standstill."""
    from xtrack.pipeline.sim.convert import observation_noise

    veh = np.repeat(np.array(["a", "b"]), 20000)
    speed = np.full(veh.size, 20.0)
    cfg = SimConfig(frame_rate_hz=10, seed=4, obs_noise_lon_m=0.2, obs_noise_lat_m=0.05, obs_noise_hz=1.0)
    nx, ny = observation_noise(veh, speed, cfg)
    assert nx.std() == pytest.approx(0.2, rel=0.1) and ny.std() == pytest.approx(0.05, rel=0.1)
    a = nx[:20000]
    assert np.corrcoef(a[:-1], a[1:])[0, 1] > 0.8  # 0.1 s apart: the same wander
    assert abs(np.corrcoef(a[:-30], a[30:])[0, 1]) < 0.2  # 3 s apart: nearly independent
    assert abs(np.corrcoef(nx[:20000], nx[20000:])[0, 1]) < 0.05
    nx2, _ = observation_noise(veh, speed, cfg)
    assert np.array_equal(nx, nx2)
    assert not np.array_equal(nx, observation_noise(veh, speed, replace(cfg, seed=5))[0])
    # a stopped vehicle is still; the noise grows to its full size by 1.5 m/s
    slow = np.r_[np.zeros(100), np.full(100, 0.75), np.full(veh.size - 200, 20.0)]
    sx, _ = observation_noise(veh, slow, cfg)
    assert (sx[:100] == 0).all() and np.allclose(sx[100:200], 0.5 * nx[100:200]) and np.array_equal(sx[200:], nx[200:])
    with pytest.raises(InputError, match="observation noise"):
        replace(cfg, obs_noise_hz=5.0).validate()


#: recording 01 of `xtrack simulate --hours 5 --workers 2 --seed 0 --frame-rate 10` as drawn before corpus
#: specs existed (its NN_simulation.json): the v1 corpus, on which the first shipped model was trained
V1_SEED0 = {"accel_scale": 0.8, "aux_length_m": 250.0, "aux_start_m": 400.0, "decel_scale": 1.14, "drop_at_m": 859.0,
            "drop_lanes": 1, "exit_share": 0.0, "flow_per_lane_veh_h": 1623.0, "frame_rate_hz": 10,
            "lane_width_m": 3.5, "lanes": 4, "lateral_resolution_m": 0.8, "lc_assertive": 1.65,
            "lc_cooperative": 0.9, "lc_keep_right": 1.22, "lc_speed_gain": 0.94, "location_id": 0,
            "max_jump_m": 5.0, "median_m": 4.5, "min_gap_m": 2.72, "minutes": 15.0, "observed_length_m": 400.0,
            "observed_start_m": 300.0, "off_ramp": False, "on_ramp": False, "ramp_flow_veh_h": 0.0,
            "ramp_length_m": 250.0, "recording_id": 1, "road_length_m": 1000.0, "seed": 0, "sigma": 0.53,
            "speed_factor_dev": 0.06, "speed_limit_mps": 30.5556, "tau_s": 1.55, "top_margin_m": 8.0,
            "truck_share": 0.01, "warmup_s": 60.0}


def test_v1_draws_are_unchanged_and_v2_draws_stay_in_its_ranges():
    from xtrack.pipeline.sim.corpus import SPECS, V1

    assert draw_config(0, 15.0, recording_id=1, spec=V1) == SimConfig.from_json(V1_SEED0)
    assert CorpusConfig(hours=5, spec="v1").configs()[0] == SimConfig.from_json(V1_SEED0)
    v2 = SPECS["v2"]
    cfgs = [draw_config(s, 15.0, spec=v2) for s in range(200)]
    for r in v2.ranges:
        if r.field in ("flow_per_lane_veh_h", "ramp_flow_veh_h", "exit_share", "aux_start_m", "aux_length_m",
                       "drop_at_m"):
            continue  # conditional fields: checked for v1's draws above
        v = np.array([getattr(c, r.field) for c in cfgs], dtype=float)
        tol = 0.5 * 10.0**-r.digits
        assert (v >= r.low * r.scale - tol).all() and (v <= r.high * r.scale + tol).all(), r.field
    assert all(c.obs_noise_lon_m > 0 and c.action_step_s > 0 for c in cfgs)
    for c in cfgs[:20]:
        c.validate()
    with pytest.raises(InputError, match="--corpus"):
        CorpusConfig(hours=1, spec="v9").validate()

