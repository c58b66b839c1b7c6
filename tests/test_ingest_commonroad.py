"""CommonRoad 2018b adapter: a hand-written diagonal two-lane scene with exact expectations, and the real US-101 files."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import commonroad as cr
from xtrack.pipeline.ingest import lanelets

THETA = 0.5  # road direction, rad (diagonal in the map frame)
U = np.array([math.cos(THETA), math.sin(THETA)])  # along the road
N = np.array([-math.sin(THETA), math.cos(THETA)])  # to the left of travel (y axis up)
LANE_W = 4.0
DT = 0.1


def _pt(s: float, d: float) -> tuple[float, float]:
    """Map point at arc length s (m) and lateral offset d (m, + = left)."""
    p = s * U + d * N
    return float(p[0]), float(p[1])


def _points(s0: float, s1: float, d: float) -> str:
    pts = [_pt(s, d) for s in np.linspace(s0, s1, 3)]
    return "".join(f"<point><x>{x!r}</x><y>{y!r}</y></point>" for x, y in pts)


def _lanelet(lid, s0, s1, d_left, adj_left=None, adj_right=None, succ=None, pred=None) -> str:
    out = f'<lanelet id="{lid}"><leftBound>{_points(s0, s1, d_left)}</leftBound>'
    out += f"<rightBound>{_points(s0, s1, d_left - LANE_W)}</rightBound>"
    if pred is not None:
        out += f'<predecessor ref="{pred}"/>'
    if succ is not None:
        out += f'<successor ref="{succ}"/>'
    if adj_left is not None:
        out += f'<adjacentLeft ref="{adj_left}" drivingDir="same"/>'
    if adj_right is not None:
        out += f'<adjacentRight ref="{adj_right}" drivingDir="same"/>'
    return out + "</lanelet>"


def _state(tag: str, step: int, s: float, d: float, v: float, a: float, ori: float) -> str:
    x, y = _pt(s, d)
    return (
        f"<{tag}><position><point><x>{x!r}</x><y>{y!r}</y></point></position>"
        f"<orientation><exact>{ori!r}</exact></orientation><time><exact>{step}</exact></time>"
        f"<velocity><exact>{v!r}</exact></velocity><acceleration><exact>{a!r}</exact></acceleration></{tag}>"
    )


def _obstacle(oid: int, path: list[tuple[float, float]], typ: str = "car", trajectory: bool = True) -> str:
    states = [
        _state("initialState" if k == 0 else "state", k, s, d, 10.0 + k, 0.5 * k, THETA + 0.01 * k)
        for k, (s, d) in enumerate(path)
    ]
    body = states[0] + (f"<trajectory>{''.join(states[1:])}</trajectory>" if trajectory else "")
    return (
        f'<obstacle id="{oid}"><role>dynamic</role><type>{typ}</type><shape><rectangle>'
        f"<length>4.0</length><width>2.0</width></rectangle></shape>{body}</obstacle>"
    )


# Track paths (s, d) per frame 0..4. Left lane d in [0, 4] (index 1), right lane d in [-4, 0] (index 2);
# lanelets 1 -> 2 (left) and 3 -> 4 (right) join at s = 50.
PATH_A = [(40, -2), (45, -2), (52, -2), (57, 1), (62, 2)]  # right lane, successor at frame 2, left at 3
PATH_B = [(30, 2), (32, 2), (34, 2), (36, 2), (38, 2)]  # left lane throughout
PATH_C = [(10, -2), (12, -2), (14, -2), (16, -2), (18, -5)]  # right lane; frame 4 outside every lanelet


def scene_xml() -> str:
    lanelets = (
        _lanelet(1, 0, 50, LANE_W, adj_right=3, succ=2)
        + _lanelet(2, 50, 100, LANE_W, adj_right=4, pred=1)
        + _lanelet(3, 0, 50, 0.0, adj_left=1, succ=4)
        + _lanelet(4, 50, 100, 0.0, adj_left=2, pred=3)
    )
    obstacles = (
        _obstacle(10, PATH_A)
        + _obstacle(20, PATH_B, typ="truck")
        + _obstacle(30, PATH_C, typ="bicycle")
        + _obstacle(40, [(80, 2)], trajectory=False)  # no trajectory: ignored
    )
    ego = '<planningProblem id="99"><initialState><time><exact>0</exact></time></initialState></planningProblem>'
    return (
        f'<?xml version="1.0" encoding="utf-8"?><commonRoad benchmarkID="TST_Road-7_2_T-1" '
        f'commonRoadVersion="2018b" timeStepSize="{DT}">{lanelets}{obstacles}{ego}</commonRoad>'
    )


@pytest.fixture
def scene(tmp_path: Path) -> Path:
    p = tmp_path / "TST_Road-7_2_T-1.xml"
    p.write_text(scene_xml())
    return p


def _read_one(path: Path) -> tuple[pl.DataFrame, S.RecordingMeta]:
    out = list(cr.read(path))
    assert len(out) == 1
    return out[0]


def test_hand_written_scene_rows(scene: Path):
    df, meta = _read_one(scene)
    assert df.columns == S.names(S.TRACKS)
    assert df.schema == pl.Schema(S.polars_schema(S.TRACKS))
    assert df[S.TRACK_ID].unique().sort().to_list() == [10, 20, 30]  # 40 has no trajectory
    assert df.height == 15
    assert df.select(S.TRACK_ID, S.FRAME).rows() == sorted(df.select(S.TRACK_ID, S.FRAME).rows())
    assert (df[S.RECORDING_ID] == "TST_Road-7_2_T-1").all()

    a = df.filter(pl.col(S.TRACK_ID) == 10)
    assert a[S.LANE_ID].to_list() == [
        2,
        2,
        2,
        1,
        1,
    ]  # successor (frame 2) keeps the index; lane change left at 3
    assert df.filter(pl.col(S.TRACK_ID) == 20)[S.LANE_ID].to_list() == [1] * 5
    assert df.filter(pl.col(S.TRACK_ID) == 30)[S.LANE_ID].to_list() == [2] * 5  # frame 4: nearest lanelet
    np.testing.assert_allclose(df[S.DRIVING_DIR_RAD].to_numpy(), THETA, atol=1e-12)

    # kinematics: velocity / acceleration projected on the file's heading
    k = np.arange(5)
    ori = THETA + 0.01 * k
    np.testing.assert_allclose(a[S.VX_MPS].to_numpy(), (10.0 + k) * np.cos(ori), rtol=1e-15)
    np.testing.assert_allclose(a[S.VY_MPS].to_numpy(), (10.0 + k) * np.sin(ori), rtol=1e-15)
    np.testing.assert_allclose(a[S.AX_MPS2].to_numpy(), 0.5 * k * np.cos(ori), rtol=1e-15)
    np.testing.assert_allclose(a[S.AY_MPS2].to_numpy(), 0.5 * k * np.sin(ori), rtol=1e-15)
    assert a[S.X_M].to_list() == [_pt(s, d)[0] for s, d in PATH_A]
    assert a[S.T_S].to_list() == [f * DT for f in range(5)]
    assert df.filter(pl.col(S.TRACK_ID) == 20)[S.VEHICLE_CLASS][0] == "truck"
    assert df.filter(pl.col(S.TRACK_ID) == 30)[S.VEHICLE_CLASS][0] == "motorcycle"
    assert (df[S.LENGTH_M] == 4.0).all() and (df[S.WIDTH_M] == 2.0).all()

    assert meta.recording_id == "TST_Road-7_2_T-1"
    assert meta.split_group == "TST_Road-7"
    assert meta.y_axis_up and meta.source_format == "commonroad"
    assert meta.frame_rate_hz == pytest.approx(10.0)
    idx = {ll["id"]: ll["lane_index"] for ll in meta.lane_geometry["lanelets"]}
    assert idx == {1: 1, 2: 1, 3: 2, 4: 2}
    assert len(meta.lane_geometry["polylines"]) == 8


def _nb(df: pl.DataFrame, tid: int, frame: int) -> dict:
    row = df.filter((pl.col(S.TRACK_ID) == tid) & (pl.col(S.FRAME) == frame)).select(S.NEIGHBOUR_COLUMNS)
    return {k: v for k, v in row.row(0, named=True).items() if v is not None}


def test_hand_written_scene_neighbours(scene: Path):
    df, _ = _read_one(scene)
    for f in (0, 1, 2):  # A right lane ahead of C; B in the left lane 10 m behind A (no overlap)
        assert _nb(df, 10, f) == {S.FOLLOWING_ID: 30, S.LEFT_FOLLOWING_ID: 20}
        assert _nb(df, 20, f) == {S.RIGHT_PRECEDING_ID: 10, S.RIGHT_FOLLOWING_ID: 30}
        assert _nb(df, 30, f) == {S.PRECEDING_ID: 10, S.LEFT_PRECEDING_ID: 20}
    for f in (
        3,
        4,
    ):  # A moved into the left lane ahead of B; C alone in the right lane, no following anywhere
        assert _nb(df, 10, f) == {S.FOLLOWING_ID: 20, S.RIGHT_FOLLOWING_ID: 30}
        assert _nb(df, 20, f) == {S.PRECEDING_ID: 10, S.RIGHT_FOLLOWING_ID: 30}
        assert _nb(df, 30, f) == {S.LEFT_PRECEDING_ID: 20}


def test_point_in_polygon_and_nearest_segment():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    pts = np.array([[1.0, 1.0], [3.0, 1.0], [-0.5, 1.0], [1.0, 1.999], [1.0, 2.5]])
    assert lanelets.points_in_polygon(pts, square).tolist() == [True, False, False, True, False]
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    dist, ang, side = lanelets.nearest_on_polyline(np.array([[5.0, 3.0], [12.0, 7.0], [-3.0, -4.0]]), line)
    np.testing.assert_allclose(dist, [3.0, 2.0, 5.0])
    np.testing.assert_allclose(ang, [0.0, math.pi / 2, 0.0])
    # left of an eastbound segment (y up) is negative; right of the northbound one positive; the last
    # point lies before the line's start: only its perpendicular component (4 m, to the right) counts
    np.testing.assert_allclose(side, [-3.0, 2.0, 4.0])


def test_split_group():
    assert cr.split_group_of("USA_US101-22_1_T-1") == "USA_US101-22"
    assert cr.split_group_of("DEU_A9-2_1_T-1") == "DEU_A9-2"


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("<commonRoad", "not a well-formed XML"),
        ("<osm/>", "not a CommonRoad scenario"),
        ('<commonRoad timeStepSize="0.1"/>', "no benchmarkID"),
        ('<commonRoad benchmarkID="X_Y-1_1_T-1" timeStepSize="0"/>', "timeStepSize"),
        ('<commonRoad benchmarkID="X_Y-1_1_T-1" timeStepSize="0.1"/>', "no lanelets"),
    ],
)
def test_bad_files_raise_input_error(tmp_path: Path, text: str, problem: str):
    p = tmp_path / "bad.xml"
    p.write_text(text)
    with pytest.raises(InputError, match=problem) as e:
        list(cr.read(p))
    assert str(p) in str(e.value)


def test_no_trajectories_is_an_input_error(tmp_path: Path):
    p = tmp_path / "empty.xml"
    p.write_text(scene_xml().replace("<trajectory>", "<ignored>").replace("</trajectory>", "</ignored>"))
    with pytest.raises(InputError, match="no dynamic obstacle"):
        list(cr.read(p))


def test_discover(tmp_path: Path, scene: Path):
    assert cr.discover(scene.parent) == [scene]
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no CommonRoad"):
        cr.discover(tmp_path / "empty")
    with pytest.raises(InputError, match="not found"):
        cr.discover(tmp_path / "missing.xml")


# ----------------------------------------------------------------------------------------------------
# real US-101 data (skips when ../shared/data is absent)
@pytest.fixture(scope="module")
def us101(us101_dir: Path):
    frames, metas, lanelet_rows = [], {}, []
    for f in cr.discover(us101_dir):
        ((df, meta),) = cr.read(f)
        frames.append(df)
        metas[meta.recording_id] = meta
        lls = meta.lane_geometry["lanelets"]
        geo = [dict(ll, left=np.array(ll["left"]), right=np.array(ll["right"])) for ll in lls]
        for ll in geo:
            ll["centre"] = lanelets.centreline(ll["left"], ll["right"])
        best, _, _, _ = lanelets.assign_lanelets(df.select(S.X_M, S.Y_M).to_numpy(), geo)
        lanelet_rows.append(pl.Series("lanelet", np.array([ll["id"] for ll in lls])[best]))
    return frames, metas, lanelet_rows


def test_us101_every_file_ingests(us101, us101_dir: Path):
    frames, metas, _ = us101
    assert len(frames) == len(list(us101_dir.glob("*.xml"))) == 53
    df = pl.concat(frames)
    assert df.schema == pl.Schema(S.polars_schema(S.TRACKS))
    # strictly increasing frames per track, consecutive steps (0.1 s)
    d = df.select(pl.col(S.FRAME).diff().over(S.RECORDING_ID, S.TRACK_ID).alias("d")).drop_nulls()
    assert (d["d"] == 1).all()
    assert (
        df.select(S.RECORDING_ID, S.TRACK_ID).unique().height == 1433
    )  # 1437 obstacles minus 4 without trajectory
    assert df[S.LANE_ID].min() == 1 and df[S.LANE_ID].max() <= 6
    assert {m.split_group for m in metas.values()} >= {"USA_US101-22", "USA_US101-1"}
    assert metas["USA_US101-22_3_T-1"].split_group == "USA_US101-22"
    # driving direction follows the diagonal road: all lanelets point roughly the same way per map
    spread = df.group_by(S.RECORDING_ID).agg(
        (pl.col(S.DRIVING_DIR_RAD).max() - pl.col(S.DRIVING_DIR_RAD).min()).alias("r")
    )
    assert spread["r"].max() < 0.35
    # lane offsets: all but a handful of centres lie inside a lanelet, within half a lane (~1.85 m) of its
    # centre line, and the traffic is spread across the lane, not biased to one side
    off = df[S.LANE_OFFSET_M]
    assert off.null_count() < 1e-3 * df.height
    assert off.abs().max() < 2.2 and 0.2 < off.abs().median() < 0.9 and abs(off.mean()) < 0.5


def test_us101_successors_keep_lane_and_lane_changes_found(us101):
    frames, metas, lanelet_rows = us101
    n_succ = n_changes = 0
    for df, lanelet in zip(frames, lanelet_rows, strict=True):
        meta = metas[df[S.RECORDING_ID][0]]
        succ = pl.DataFrame(
            [(ll["id"], s) for ll in meta.lane_geometry["lanelets"] for s in ll["successors"]],
            schema={"prev_ll": pl.Int64, "lanelet": pl.Int64},
            orient="row",
        )
        d = (
            df.with_columns(lanelet)
            .with_columns(
                pl.col("lanelet").shift().over(S.TRACK_ID).alias("prev_ll"),
                pl.col(S.LANE_ID).shift().over(S.TRACK_ID).alias("prev_lane"),
            )
            .filter(pl.col("prev_ll").is_not_null())
        )
        moves = d.filter(pl.col("prev_ll") != pl.col("lanelet"))
        on_succ = moves.join(succ, on=["prev_ll", "lanelet"], how="semi")
        assert (on_succ["prev_lane"] == on_succ[S.LANE_ID]).all()
        n_succ += on_succ.height
        n_changes += d.filter(pl.col("prev_lane") != pl.col(S.LANE_ID)).height
    assert n_succ > 300  # measured 517 successor transitions
    assert 100 < n_changes < 400  # measured 126 lane changes over the 53 files


def _assert_matches_xml(df: pl.DataFrame, path: Path, obstacle_id: int) -> None:
    """Rows of one obstacle equal the XML's states (positions exact, velocity projected on the heading)."""
    ob = next(o for o in ET.parse(path).getroot().iter("obstacle") if o.get("id") == str(obstacle_id))
    states = [ob.find("initialState"), *ob.find("trajectory")]
    df = df.filter(pl.col(S.TRACK_ID) == obstacle_id)
    assert df.height == len(states)
    for k in (0, 2, len(states) - 1):
        st = states[k]
        row = df.row(k, named=True)
        assert row[S.FRAME] == int(st.findtext("time/exact"))
        assert row[S.T_S] == pytest.approx(0.1 * row[S.FRAME], abs=1e-12)
        assert row[S.X_M] == float(st.findtext("position/point/x"))
        assert row[S.Y_M] == float(st.findtext("position/point/y"))
        v, o = float(st.findtext("velocity/exact")), float(st.findtext("orientation/exact"))
        assert row[S.VX_MPS] == pytest.approx(v * math.cos(o), abs=1e-12)
        assert row[S.VY_MPS] == pytest.approx(v * math.sin(o), abs=1e-12)
        acc = st.findtext("acceleration/exact")  # some US-101 states have no acceleration -> null
        if acc is None:
            assert row[S.AX_MPS2] is None and row[S.AY_MPS2] is None
        else:
            assert row[S.AX_MPS2] == pytest.approx(float(acc) * math.cos(o), abs=1e-12)
    assert df[S.LENGTH_M][0] == float(ob.findtext("shape/rectangle/length"))
    assert df[S.WIDTH_M][0] == float(ob.findtext("shape/rectangle/width"))


FIXTURE = Path(__file__).parent / "data" / "commonroad" / "USA_US101-8_2_T-1.xml"


def test_real_fixture_file():
    df, meta = _read_one(FIXTURE)
    assert df.schema == pl.Schema(S.polars_schema(S.TRACKS))
    assert df.height == 280 and df[S.TRACK_ID].n_unique() == 10  # 10 vehicles x 28 steps
    assert sorted(df[S.LANE_ID].unique().to_list()) == [1, 2, 3, 4, 5]  # 5 parallel lanelets, no successors
    assert meta.split_group == "USA_US101-8"
    assert [
        ll["lane_index"] for ll in sorted(meta.lane_geometry["lanelets"], key=lambda ll: ll["lane_index"])
    ] == [1, 2, 3, 4, 5]
    _assert_matches_xml(df, FIXTURE, 34)
    # the centre lies inside its lane's polygon for every row of this file
    lls = {ll["lane_index"]: ll for ll in meta.lane_geometry["lanelets"]}
    for k, ll in lls.items():
        pts = df.filter(pl.col(S.LANE_ID) == k).select(S.X_M, S.Y_M).to_numpy()
        poly = np.concatenate([np.array(ll["left"]), np.array(ll["right"])[::-1]])
        assert lanelets.points_in_polygon(pts, poly).all()


def test_us101_spot_check_obstacle_against_xml(us101, us101_dir: Path):
    frames, _, _ = us101
    path = us101_dir / "USA_US101-11_1_T-1.xml"
    df = next(f for f in frames if f[S.RECORDING_ID][0] == "USA_US101-11_1_T-1")
    _assert_matches_xml(df, path, 69)
    first = df.filter(pl.col(S.TRACK_ID) == 69).row(0, named=True)
    assert first[S.X_M] == 79.4848 and first[S.VX_MPS] == pytest.approx(16.764 * math.cos(-0.67219))


def test_cli_ingest_commonroad(tmp_path: Path, scene: Path):
    from typer.testing import CliRunner

    from xtrack.cli.main import app
    from xtrack.pipeline.io import read_parquet, recordings

    runner = CliRunner(env={"COLUMNS": "300"})
    out = tmp_path / "tracks.parquet"
    res = runner.invoke(
        app, ["ingest", str(FIXTURE), str(scene), "--format", "commonroad", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    df, meta = read_parquet(out)
    assert df.height == 280 + 15
    recs = recordings(meta)
    assert set(recs) == {"USA_US101-8_2_T-1", "TST_Road-7_2_T-1"}
    assert recs["TST_Road-7_2_T-1"].lane_geometry["lanelets"][2]["lane_index"] == 2

    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad")
    res = runner.invoke(
        app, ["ingest", str(bad), "--format", "commonroad", "--out", str(tmp_path / "o.parquet")]
    )
    assert res.exit_code == 2
    assert "not a well-formed XML" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "o.parquet").exists()
