"""`xtrack simulate`: SUMO highway -> highD CSVs.

Hand-computed conversion cases run everywhere; the tests that run SUMO skip when it is not installed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import sumo as sumo_ingest
from xtrack.pipeline.schema import DRIVING_DIR_RAD, LANE_ID, TRACK_ID
from xtrack.pipeline.sim import SimConfig, convert, network, tools
from xtrack.pipeline.sim import run as sim_run

try:
    tools.find_sumo()
    HAVE_SUMO = True
except InputError:
    HAVE_SUMO = False
needs_sumo = pytest.mark.skipif(not HAVE_SUMO, reason="SUMO not installed (pip install 'xtrack[sim]')")

RUNNER = CliRunner(env={"COLUMNS": "300"})
#: the FCD columns the conversion reads, in the order of the hand-built rows below
FCD_IN = [sumo_ingest.FCD_T, sumo_ingest.FCD_ID, sumo_ingest.FCD_X, sumo_ingest.FCD_Y, sumo_ingest.FCD_ANGLE,
          sumo_ingest.FCD_TYPE, sumo_ingest.FCD_SPEED, sumo_ingest.FCD_ACC]  # fmt: skip


# ----------------------------------------------------------------------------------------------------
# Geometry and conversion on hand-built FCD (no SUMO needed)


def test_geometry_3_lanes_hand_computed():
    g = network.geometry(SimConfig(lanes=3))
    # top margin 8, then 3 lanes of 3.5 m, a 4.5 m median, 3 lanes
    assert g.upper_markings == (8.0, 11.5, 15.0, 18.5)
    assert g.lower_markings == (23.0, 26.5, 30.0, 33.5)
    assert g.y_offset_m == 8.0 + 3 * 3.5 + 4.5


@pytest.mark.parametrize(
    ("lanes", "centres", "expected"),
    [
        pytest.param(3, [9.75, 13.25, 16.75, 20.0, 24.75, 28.25, 31.75], [2, 3, 4, 5, 6, 7, 8], id="2x3"),
        pytest.param(2, [9.75, 13.25, 17.0, 21.25, 24.75], [2, 3, 4, 5, 6], id="2x2"),
    ],
)
def test_lane_ids_follow_highd_numbering(lanes, centres, expected):
    g = network.geometry(SimConfig(lanes=lanes))
    assert convert.lane_ids(np.array(centres), g).tolist() == expected


def _fcd(rows: list[tuple]) -> pl.DataFrame:
    return pl.DataFrame(rows, schema=FCD_IN, orient="row")


def test_fcd_to_highd_hand_computed_scene():
    cfg = SimConfig(minutes=1.0)  # warm-up 60 s, observed x in [300, 700] (SUMO)
    rows = [
        # t, id, x_front, y, angle, type, speed, acc
        # A: eastbound (lower, dir 2), SUMO lane 1 (y = -5.25), car_mid L 4.7 W 1.9
        (60.00, "lower.0", 500.0, -5.25, 90.0, "car_mid", 30.0, 1.0),
        (60.04, "lower.0", 501.2, -5.25, 90.0, "car_mid", 30.0, 1.0),
        # B: same lane, 25.3 m bumper gap ahead of A at frame 1, slower
        (60.00, "lower.1", 530.0, -5.25, 90.0, "car_mid", 25.0, 0.0),
        (60.04, "lower.1", 531.0, -5.25, 90.0, "car_mid", 25.0, 0.0),
        # C: westbound truck (upper, dir 1), SUMO lane 0 = outer lane, y = 4.5 + 2.5 * 3.5
        (60.04, "upper.0", 400.0, 13.25, 270.0, "truck_semi", 25.0, -0.5),
        # dropped: before the end of warm-up, and outside the observed section
        (59.96, "lower.0", 498.8, -5.25, 90.0, "car_mid", 30.0, 1.0),
        (60.00, "lower.2", 100.0, -1.75, 90.0, "car_mid", 30.0, 0.0),
        # D: teleported (frames 1 and 3 only) -> two highD tracks
        (60.00, "lower.3", 650.0, -8.75, 90.0, "car_small", 30.0, 0.0),
        (60.08, "lower.3", 652.4, -8.75, 90.0, "car_small", 30.0, 0.0),
    ]
    tracks, meta, rec = convert.fcd_to_highd(_fcd(rows), cfg)
    assert tracks.columns == list(convert.HIGHD_TRACKS)
    assert meta.columns == list(convert.HIGHD_TRACKS_META)
    assert rec.columns == list(convert.HIGHD_RECORDING_META)
    # ids by (initialFrame, SUMO id): lower.0 -> 1, lower.1 -> 2, lower.3 -> 3, upper.0 -> 4, lower.3 again -> 5
    assert meta.select("id", "initialFrame", "numFrames", "drivingDirection", "class").rows() == [
        (1, 1, 2, 2, "Car"),
        (2, 1, 2, 2, "Car"),
        (3, 1, 1, 2, "Car"),
        (4, 2, 1, 1, "Truck"),
        (5, 3, 1, 2, "Car"),
    ]
    a1 = tracks.filter((pl.col("id") == 1) & (pl.col("frame") == 1)).row(0, named=True)
    # centre x: 500 - 4.7/2 - 300 = 197.65; centre y: 5.25 + 23 = 28.25
    assert a1["x"] == pytest.approx(197.65 - 2.35)
    assert a1["y"] == pytest.approx(28.25 - 0.95)
    assert (a1["width"], a1["height"]) == (4.7, 1.9)
    assert a1["xVelocity"] == pytest.approx(30.0) and a1["yVelocity"] == pytest.approx(0.0, abs=1e-9)
    assert a1["xAcceleration"] == pytest.approx(1.0)
    assert a1["laneId"] == 7
    assert a1["precedingId"] == 2 and a1["followingId"] == 0
    # gap: B's rear 527.65 - 2.35 = 525.3 minus A's front 500 -> 25.3 m; closing 5 m/s
    assert a1["dhw"] == pytest.approx(25.3)
    assert a1["thw"] == pytest.approx(25.3 / 30.0)
    assert a1["ttc"] == pytest.approx(25.3 / 5.0)
    assert a1["precedingXVelocity"] == pytest.approx(25.0)
    assert a1["frontSightDistance"] == pytest.approx(400.0 - 200.0)
    assert a1["backSightDistance"] == pytest.approx(195.3)
    b1 = tracks.filter((pl.col("id") == 2) & (pl.col("frame") == 1)).row(0, named=True)
    assert b1["followingId"] == 1 and b1["precedingId"] == 0 and b1["dhw"] == 0.0 and b1["ttc"] == 0.0
    # D at frame 1 in SUMO lane 0, right of A and B, 120 m ahead of B: B is its nearest left follower
    d1 = tracks.filter(pl.col("id") == 3).row(0, named=True)
    assert d1["laneId"] == 8 and d1["leftFollowingId"] == 2 and d1["leftAlongsideId"] == 0
    c = tracks.filter(pl.col("id") == 4).row(0, named=True)
    # truck front at 400 moving -x: centre 408.25 -> image 108.25, box from 100.0; y centre -13.25 + 23
    assert c["x"] == pytest.approx(100.0) and c["width"] == 16.5
    assert c["y"] == pytest.approx(9.75 - 2.55 / 2)
    assert c["xVelocity"] == pytest.approx(-25.0) and c["xAcceleration"] == pytest.approx(0.5)
    assert c["laneId"] == 2
    # travelling -x: the far end of the section is x = 0, the truck's front is at 100.0
    assert c["frontSightDistance"] == pytest.approx(100.0)
    assert c["backSightDistance"] == pytest.approx(400.0 - 116.5)
    m1 = meta.filter(pl.col("id") == 1).row(0, named=True)
    assert m1["traveledDistance"] == pytest.approx(1.2)
    assert m1["minDHW"] == pytest.approx(25.1)  # frame 2: B's rear 531 - 4.7 = 526.3, A's front 501.2
    assert meta.filter(pl.col("id") == 2)["minDHW"][0] == -1.0
    r = rec.row(0, named=True)
    assert r["numVehicles"] == 5 and r["numCars"] == 4 and r["numTrucks"] == 1
    assert r["upperLaneMarkings"] == "8.00;11.50;15.00;18.50"
    assert r["lowerLaneMarkings"] == "23.00;26.50;30.00;33.50"
    assert r["frameRate"] == 25 and r["duration"] == 60.0


# ----------------------------------------------------------------------------------------------------
# Real SUMO runs (2 minutes recorded; ~3 s each)

SIM_MINUTES = 2.0


def _simulate(out: Path, seed: int, minutes: float = SIM_MINUTES, fmt: str = "highd") -> Path:
    res = RUNNER.invoke(app, ["simulate", "--out", str(out), "--minutes", str(minutes), "--seed", str(seed),
                              "--format", fmt])  # fmt: skip
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def rec_dir(tmp_path_factory) -> Path:
    if not HAVE_SUMO:
        pytest.skip("SUMO not installed (pip install 'xtrack[sim]')")
    return _simulate(tmp_path_factory.mktemp("sim") / "seed0", seed=0)


@pytest.fixture(scope="module")
def tables(rec_dir) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    return tuple(pl.read_csv(p) for p in convert.highd_paths(rec_dir))


@needs_sumo
def test_output_passes_the_highd_reader(rec_dir, tables):
    from xtrack.pipeline.ingest import highd

    units = highd.discover(rec_dir)
    assert [u.name for u in units] == ["01_tracks.csv"]
    frames = list(highd.read(units[0]))
    assert len(frames) == 1
    df, meta = frames[0]
    tracks, tmeta, _ = tables
    assert df.height == tracks.height and meta.frame_rate_hz == 25 and not meta.y_axis_up
    # both carriageways, and only the six lane ids of a 2x3 highD road
    assert sorted(df.get_column(DRIVING_DIR_RAD).unique().round(6).to_list()) == [0.0, round(np.pi, 6)]
    assert set(df.get_column(LANE_ID).unique().to_list()) <= {2, 3, 4, 6, 7, 8}
    assert df.get_column(TRACK_ID).n_unique() == tmeta.height
    # and the ingest stage's validation (what `xtrack ingest --format highd` runs)
    from xtrack.pipeline.ingest import ingest

    out = rec_dir.parent / "ingested" / "tracks.parquet"
    ingest([rec_dir], "highd", out)
    assert pl.read_parquet(out).height == tracks.height
    # ids 1..N; every track has contiguous frames and numFrames rows
    assert tmeta.get_column("id").to_list() == list(range(1, tmeta.height + 1))
    per = tracks.group_by("id").agg(n=pl.len(), lo=pl.col("frame").min(), hi=pl.col("frame").max()).sort("id")
    assert (per["hi"] - per["lo"] + 1 == per["n"]).all()
    assert (per["n"] == tmeta["numFrames"]).all() and (per["lo"] == tmeta["initialFrame"]).all()
    # drivingDirection 1 moves -x, 2 moves +x; direction-1 vehicles sit above the median
    j = tracks.join(tmeta.select("id", "drivingDirection"), on="id")
    assert (j.filter(pl.col("drivingDirection") == 1)["xVelocity"] < 0).all()
    assert (j.filter(pl.col("drivingDirection") == 2)["xVelocity"] > 0).all()
    assert (j.filter(pl.col("drivingDirection") == 1)["laneId"] <= 4).all()
    # highD-like density: ~2,000 veh/h per direction -> ~65 vehicles per direction in 2 minutes
    counts = tmeta.group_by("drivingDirection").len().sort("drivingDirection")["len"].to_list()
    assert all(40 <= c <= 120 for c in counts), counts
    assert 0.05 < (tmeta["class"] == "Truck").mean() < 0.3


@needs_sumo
def test_lane_changes_left_and_right_in_both_directions(tables):
    tracks, tmeta, _ = tables
    d = tracks.join(tmeta.select("id", "drivingDirection"), on="id").sort("id", "frame")
    d = d.with_columns(
        dl=pl.col("laneId").diff().over("id"),
        cy=pl.col("y") + pl.col("height") / 2,
    )
    ch = d.filter(pl.col("dl").is_not_null() & (pl.col("dl") != 0))
    assert (ch["dl"].abs() == 1).all()  # one lane at a time
    # relative to travel: on dir 2 (+x, y down) right = laneId up; on dir 1 (-x) right = laneId down
    ch = ch.with_columns(
        side=pl.when((pl.col("dl") > 0) == (pl.col("drivingDirection") == 2))
        .then(pl.lit("right"))
        .otherwise(pl.lit("left"))
    )
    counts = {
        (r["drivingDirection"], r["side"]): r["len"]
        for r in ch.group_by("drivingDirection", "side").len().iter_rows(named=True)
    }
    for key in [(1, "left"), (1, "right"), (2, "left"), (2, "right")]:
        assert counts.get(key, 0) >= 2, counts
    # lateral motion is continuous (sublane model): the centre moves < 0.1 m per 40 ms frame
    assert d.select(pl.col("cy").diff().over("id").abs().max()).item() < 0.1
    # and the lateral velocity at the change points the way of the change
    assert ((ch["yVelocity"] * ch["dl"]) > 0).mean() > 0.9
    # numLaneChanges counts the same changes
    assert int(tmeta["numLaneChanges"].sum()) == ch.height


@needs_sumo
def test_neighbours_consistent_with_positions(tables):
    tracks, tmeta, _ = tables
    d = tracks.join(tmeta.select("id", "drivingDirection"), on="id").with_columns(
        lon=pl.when(pl.col("drivingDirection") == 1).then(-1.0).otherwise(1.0)
        * (pl.col("x") + pl.col("width") / 2),
        # lane index increasing to the left of travel
        left_rank=pl.when(pl.col("drivingDirection") == 1)
        .then(pl.col("laneId"))
        .otherwise(-pl.col("laneId")),
    )
    other = d.select("frame", pl.col("id").alias("nid"), pl.col("lon").alias("n_lon"), pl.col("width").alias("n_len"),
                     pl.col("left_rank").alias("n_rank"), pl.col("drivingDirection").alias("n_dir"))  # fmt: skip
    checked = 0
    for col, lane_off, rel in [
        ("precedingId", 0, "ahead"),
        ("followingId", 0, "behind"),
        ("leftPrecedingId", 1, "ahead_clear"),
        ("leftAlongsideId", 1, "overlap"),
        ("leftFollowingId", 1, "behind_clear"),
        ("rightPrecedingId", -1, "ahead_clear"),
        ("rightAlongsideId", -1, "overlap"),
        ("rightFollowingId", -1, "behind_clear"),
    ]:
        j = d.filter(pl.col(col) != 0).join(
            other, left_on=["frame", col], right_on=["frame", "nid"], how="left"
        )
        assert j["n_lon"].null_count() == 0, f"{col} names a vehicle absent at that frame"
        assert (j["n_dir"] == j["drivingDirection"]).all(), col
        assert (j["n_rank"] == j["left_rank"] + lane_off).all(), f"{col} is not in the expected lane"
        dlon = j["n_lon"] - j["lon"]
        half = (j["n_len"] + j["width"]) / 2
        ok = {
            "ahead": dlon > 0,
            "behind": dlon < 0,
            "ahead_clear": dlon >= half - 1e-6,
            "behind_clear": dlon <= -half + 1e-6,
            "overlap": dlon.abs() < half + 1e-6,
        }[rel]
        assert ok.all(), col
        checked += j.height
    assert checked > 10_000
    # the preceding vehicle is the *nearest* one ahead in the lane: order each lane by lon
    lane = d.sort("frame", "drivingDirection", "laneId", "lon").with_columns(
        nxt=pl.col("id").shift(-1).over("frame", "drivingDirection", "laneId").fill_null(0)
    )
    assert (lane["nxt"] == lane["precedingId"]).all()
    # dhw is the bumper gap to the preceding vehicle and 0 without one
    assert (d.filter(pl.col("precedingId") == 0)["dhw"] == 0).all()
    assert (d.filter(pl.col("precedingId") != 0)["dhw"] > 0).all()


@needs_sumo
def test_same_seed_identical_different_seed_differs(rec_dir, tmp_path):
    again = _simulate(tmp_path / "again", seed=0)
    other = _simulate(tmp_path / "other", seed=1)
    for a, b, c in zip(convert.highd_paths(rec_dir), convert.highd_paths(again), convert.highd_paths(other)):
        assert a.read_bytes() == b.read_bytes(), a.name
        if a.name.endswith("_tracks.csv"):
            assert a.read_bytes() != c.read_bytes()


@needs_sumo
def test_format_sumo_writes_fcd_xml_after_warmup(tmp_path):
    out = _simulate(tmp_path / "fcd", seed=0, minutes=0.1, fmt="sumo")
    xml, vtypes, net = sim_run.sumo_paths(out)
    record = sim_run.simulation_path(out)
    # simulate records what it wrote in the folder's manifest (io.MANIFEST), so a later simulate may replace it
    written = sorted(p.name for p in (xml, vtypes, net, record))
    assert sorted(p.name for p in out.iterdir()) == sorted([io.MANIFEST, *written])
    assert io.read_manifest(out) == {"stage": "simulate", "files": written}
    assert sim_run.read_simulation(record) == SimConfig(minutes=0.1, seed=0)
    sizes = json.loads(vtypes.read_text())
    assert sizes["truck_semi"] == {"length": 16.5, "width": 2.55, "class": "truck"}
    assert '<lane id="upper_0"' in net.read_text()
    text = xml.read_text()
    times = [float(t) for t in re.findall(r'<timestep time="([0-9.]+)"', text)]
    assert times[0] == pytest.approx(60.0) and len(times) == 150  # 6 s at 25 Hz
    assert 'acceleration="' in text and 'id="upper.' in text and 'id="lower.' in text


def test_missing_sumo_exits_2_naming_the_extra(tmp_path, monkeypatch):
    monkeypatch.setenv(tools.SUMO_BINARY_ENV, str(tmp_path / "nonexistent" / "sumo"))
    out = tmp_path / "out"
    res = RUNNER.invoke(app, ["simulate", "--out", str(out), "--minutes", "1"])
    assert res.exit_code == 2
    assert "pip install 'xtrack[sim]'" in res.output
    assert "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        pytest.param(["--minutes", "0"], "--minutes", id="zero_minutes"),
        pytest.param(["--lanes", "9"], "--lanes", id="too_many_lanes"),
        pytest.param(["--format", "csv"], "--format", id="bad_format"),
    ],
)
def test_bad_options_exit_2_and_write_nothing(tmp_path, args, needle):
    out = tmp_path / "out"
    res = RUNNER.invoke(app, ["simulate", "--out", str(out), *args])
    assert res.exit_code == 2 and needle in res.output
    assert not out.exists()


@needs_sumo
def test_fcd_xml_converts_like_the_parquet_path(tmp_path):
    """The --format sumo XML (4 decimals) read back and converted gives the highD rows of the same run."""
    minutes = 0.1
    xml_dir = _simulate(tmp_path / "xml", seed=2, minutes=minutes, fmt="sumo")
    csv_dir = _simulate(tmp_path / "csv", seed=2, minutes=minutes)
    fcd = sumo_ingest.read_fcd(sim_run.sumo_paths(xml_dir)[0])
    assert fcd[sumo_ingest.FCD_T].min() == pytest.approx(60.0)
    tracks, _, _ = convert.fcd_to_highd(fcd, SimConfig(minutes=minutes, seed=2))
    ref = pl.read_csv(convert.highd_paths(csv_dir)[0])
    assert tracks.height == ref.height
    assert (
        tracks["id"].to_list() == ref["id"].to_list()
        and tracks["laneId"].to_list() == ref["laneId"].to_list()
    )
    for c in ("x", "y", "xVelocity", "dhw"):
        assert np.abs(tracks[c].to_numpy() - ref[c].to_numpy()).max() < 2e-3, c


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        pytest.param(["--config", "x.json", "--seed", "3"], "x.json: --config rebuilds the recording as recorded; "
                     "drop --seed", id="config_and_seed"),
        pytest.param(["--hours", "1", "--lanes", "2"], "--lanes is drawn per seed with --hours", id="hours_lanes"),
        pytest.param(["--hours", "1", "--format", "sumo"], "--hours writes highD recordings only", id="hours_sumo"),
        pytest.param(["--workers", "2"], "--workers is an option of a corpus: use it with --hours", id="workers"),
        pytest.param(["--corpus", "v2"], "--corpus is an option of a corpus", id="corpus"),
    ],
)
def test_options_that_do_not_go_together_exit_2_before_anything(tmp_path, args, needle):
    """The rules live in ``pipeline.sim.config.check_options``; the command reports them in one line."""
    out = tmp_path / "out"
    res = RUNNER.invoke(app, ["simulate", "--out", str(out), *args])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.stderr
    assert not out.exists()


def test_check_options_takes_the_first_option_set_in_command_line_order():
    from xtrack.pipeline.sim.config import check_options

    given = {"--minutes": None, "--seed": None, "--lanes": 2, "--frame-rate": 10, "--hours": None}
    with pytest.raises(InputError, match="drop --lanes"):
        check_options(given, config=Path("c.json"))
    check_options(given)  # one recording: --lanes and --frame-rate are its own settings
    check_options({"--hours": 1.0, "--workers": 2, "--corpus": "v2"}, hours=1.0)
