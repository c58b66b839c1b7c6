"""SUMO FCD adapter on a hand-written FCD (XML and both Parquet namings): front bumper -> centre,
compass angles, vType sizes, lane index, two carriageways, a lane change."""

from __future__ import annotations

import json
import math
from pathlib import Path

import polars as pl
import pytest

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import ingest, sumo
from xtrack.pipeline.io import read_parquet, recordings
from xtrack.pipeline.schema import NEIGHBOUR_COLUMNS, TRACKS, polars_schema

N = None
# time, id, x (front), y (front), angle (compass deg), type, speed, pos, lane, acceleration
# "lower" runs east (angle 90; lane 0 = rightmost = southmost y -4.8, lane 1 at y -1.6); veh1 changes from
# lane 0 to lane 1 at t = 0.04. "upper" runs west (angle 270). veh2 is a 16.5 m truck (from vtypes).
FCD_ROWS = [
    (0.00, "veh1", 100.0, -4.8, 90.0, "passenger", 30.0, 100.0, "lower_0", 0.5),
    (0.00, "veh2", 130.0, -4.8, 90.0, "truck", 25.0, 130.0, "lower_0", 0.0),
    (0.00, "veh3", 110.0, 4.8, 270.0, "car", 28.0, 90.0, "upper_0", -1.0),
    (0.04, "veh1", 101.2, -1.6, 90.0, "passenger", 30.0, 101.2, "lower_1", 0.5),
    (0.04, "veh2", 131.0, -4.8, 90.0, "truck", 25.0, 131.0, "lower_0", 0.0),
    (0.04, "veh3", 108.88, 4.8, 270.0, "car", 28.0, 91.12, "upper_0", -1.0),
]
VTYPES = {
    "car": {"length": 4.5, "width": 1.8, "class": "car"},
    "truck": {"length": 16.5, "width": 2.55, "class": "truck"},
}
# (track, frame) -> centre x, centre y, length, class, lane, vx, vy, neighbours
EXPECTED = {
    (1, 0): (97.5, -4.8, 5.0, "car", 0, 30.0, 0.0, (2, N, N, N, N, N, N, N)),
    (1, 1): (98.7, -1.6, 5.0, "car", 1, 30.0, 0.0, (N, N, N, N, N, 2, N, N)),
    (2, 0): (121.75, -4.8, 16.5, "truck", 0, 25.0, 0.0, (N, 1, N, N, N, N, N, N)),
    (2, 1): (122.75, -4.8, 16.5, "truck", 0, 25.0, 0.0, (N, N, N, N, 1, N, N, N)),
    (3, 0): (112.25, 4.8, 4.5, "car", 0, -28.0, 0.0, (N,) * 8),
    (3, 1): (111.13, 4.8, 4.5, "car", 0, -28.0, 0.0, (N,) * 8),
}
NET = """<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20">
    <edge id=":J1_0" function="internal"><lane id=":J1_0_0" index="0" speed="30" length="1" shape="200,-4.8 201,-4.8"/></edge>
    <edge id="lower" from="J0" to="J1" priority="1">
        <lane id="lower_0" index="0" speed="36.11" length="200" shape="0.00,-4.80 200.00,-4.80"/>
        <lane id="lower_1" index="1" speed="36.11" length="200" shape="0.00,-1.60 200.00,-1.60"/>
    </edge>
    <edge id="upper" from="J1" to="J0" priority="1">
        <lane id="upper_0" index="0" speed="36.11" length="200" shape="200.00,4.80 0.00,4.80"/>
    </edge>
</net>
"""


def write_xml(path: Path, rows=FCD_ROWS) -> Path:
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "",
        '<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">',
    ]
    for t in sorted({r[0] for r in rows}):
        out.append(f'    <timestep time="{t:.2f}">')
        for r in (r for r in rows if r[0] == t):
            _, vid, x, y, ang, typ, spd, pos, lane, acc = r
            out.append(
                f'        <vehicle id="{vid}" x="{x:.2f}" y="{y:.2f}" angle="{ang:.2f}" type="{typ}" speed="{spd:.2f}" '
                f'pos="{pos:.2f}" lane="{lane}" slope="0.00" acceleration="{acc:.2f}"/>'
            )
        out.append("    </timestep>")
    out.append('    <timestep time="0.08"/>')  # SUMO writes empty timesteps once the network is empty
    out.append("</fcd-export>")
    path.write_text("\n".join(out) + "\n")
    return path


def write_parquet(path: Path, sumo_names: bool = True) -> Path:
    cols = ["time", "id", "x", "y", "angle", "type", "speed", "pos", "lane", "acceleration"]
    df = pl.DataFrame(FCD_ROWS, schema=cols, orient="row", infer_schema_length=None)
    if sumo_names:  # what sumo 1.28 writes with --fcd-output x.parquet (float32 for most attributes)
        df = df.rename({c: ("timestep_time" if c == "time" else f"vehicle_{c}") for c in cols}).with_columns(
            pl.col("vehicle_angle", "vehicle_speed", "vehicle_pos", "vehicle_acceleration").cast(pl.Float32),
            pl.lit(None, dtype=pl.String).alias("vehicle_edge"),
            pl.lit(0.0, dtype=pl.Float32).alias("vehicle_slope"),
        )
    df.write_parquet(path)
    return path


@pytest.fixture
def vtypes(tmp_path) -> Path:
    p = tmp_path / "vtypes.json"
    p.write_text(json.dumps(VTYPES))
    return p


def _check(df: pl.DataFrame, rec: str, tol: float = 1e-9) -> None:
    df = df.sort("track_id", "frame")  # the adapter yields file order (time-major); ingest sorts
    assert df.schema == pl.Schema(polars_schema(TRACKS))
    assert df["recording_id"].unique().to_list() == [rec]
    assert df.select("track_id", "frame").rows() == sorted(EXPECTED)
    for r in df.iter_rows(named=True):
        x, y, length, cls, lane, vx, vy, nbs = EXPECTED[(r["track_id"], r["frame"])]
        assert (r["x_m"], r["y_m"]) == (pytest.approx(x, abs=tol), pytest.approx(y, abs=tol))
        assert (r["length_m"], r["vehicle_class"], r["lane_id"]) == (length, cls, lane)
        assert (r["vx_mps"], r["vy_mps"]) == (pytest.approx(vx, abs=1e-5), pytest.approx(vy, abs=1e-5))
        assert r["t_s"] == pytest.approx(r["frame"] * 0.04)
        assert tuple(r[c] for c in NEIGHBOUR_COLUMNS) == nbs, (r["track_id"], r["frame"])
        # east-bound: 0; west-bound: pi (either sign of the wrap)
        assert math.cos(r["driving_dir_rad"]) == pytest.approx(1.0 if r["track_id"] < 3 else -1.0)
        assert math.sin(r["driving_dir_rad"]) == pytest.approx(0.0, abs=1e-9)


def test_xml(tmp_path, vtypes):
    ((df, meta),) = sumo.read(write_xml(tmp_path / "run_fcd.xml"), vtypes=vtypes)
    _check(df, "run_fcd")
    assert (
        meta.frame_rate_hz == pytest.approx(25.0) and meta.y_axis_up is True and meta.source_format == "sumo"
    )
    assert meta.lane_geometry["sumo_vehicle_ids"] == {"veh1": 1, "veh2": 2, "veh3": 3}
    veh1 = df.filter(pl.col("track_id") == 1).row(0, named=True)
    assert veh1["ax_mps2"] == pytest.approx(0.5) and veh1["width_m"] == 1.8
    assert df.filter(pl.col("track_id") == 2)["width_m"].to_list() == [2.55, 2.55]


@pytest.mark.parametrize("sumo_names", [True, False], ids=["sumo_parquet_names", "plain_names"])
def test_parquet(tmp_path, vtypes, sumo_names):
    ((df, _),) = sumo.read(write_parquet(tmp_path / "fcd.parquet", sumo_names), vtypes=vtypes)
    _check(df, "fcd", tol=1e-4)  # float32 angles in SUMO's Parquet


def test_net_gives_directions_and_polylines(tmp_path, vtypes):
    net = tmp_path / "road.net.xml"
    net.write_text(NET)
    ((df, meta),) = sumo.read(write_xml(tmp_path / "fcd.xml"), vtypes=vtypes, net=net)
    _check(df, "fcd")
    assert df.filter(pl.col("track_id") == 3)["driving_dir_rad"].to_list() == [math.pi, math.pi]
    # internal junction lanes are not drawn
    assert meta.lane_geometry["polylines"] == [
        [[0.0, -4.8], [200.0, -4.8]],
        [[0.0, -1.6], [200.0, -1.6]],
        [[200.0, 4.8], [0.0, 4.8]],
    ]


def test_default_sizes_by_type_prefix_and_xml_vtypes(tmp_path):
    rows = [
        (0.0, "a", 50.0, 0.0, 0.0, "truck_heavy", 20.0, 0.0, "e_0", 0.0),
        (0.0, "b", 60.0, 0.0, 0.0, "moto", 20.0, 0.0, "e_1", 0.0),
    ]
    fcd = write_xml(tmp_path / "f.xml", rows)
    ((df, meta),) = sumo.read(fcd)
    # north-bound (angle 0): centre = front - length/2 along +y; ids without numbers -> sorted index
    assert df.select("track_id", "vehicle_class", "length_m", "y_m").rows() == [
        (0, "truck", 12.0, -6.0),
        (1, "motorcycle", 2.2, -1.1),
    ]
    assert meta.lane_geometry["sumo_vehicle_ids"] == {"a": 0, "b": 1}
    rou = tmp_path / "demand.rou.xml"
    rou.write_text('<routes><vType id="truck_heavy" length="18.75" width="2.6" vClass="trailer"/></routes>')
    ((df, _),) = sumo.read(fcd, vtypes=rou)
    assert df.select("vehicle_class", "length_m", "width_m").row(0) == ("truck", 18.75, 2.6)


def test_track_id_fallback_when_suffixes_collide():
    assert sumo._track_ids(pl.Series(["f.0", "t.0", "f.1"])) == {"f.0": 0, "f.1": 1, "t.0": 2}
    assert sumo._track_ids(pl.Series(["veh12", "veh3", "7"])) == {"7": 7, "veh12": 12, "veh3": 3}


def test_bad_fcd(tmp_path):
    other = tmp_path / "routes.xml"
    other.write_text("<routes>\n<vehicle id='x'/>\n</routes>\n")
    with pytest.raises(InputError, match="not a SUMO FCD file"):
        list(sumo.read(other))
    dup = write_xml(tmp_path / "dup.xml", FCD_ROWS + [FCD_ROWS[0]])
    with pytest.raises(InputError, match="vehicle 'veh1' at time 0.0 appears twice"):
        list(sumo.read(dup))
    bad = tmp_path / "bad.parquet"
    pl.DataFrame({"timestep_time": [0.0], "vehicle_id": ["a"], "vehicle_xx": [1.0]}).write_parquet(bad)
    with pytest.raises(InputError, match="missing column 'x'"):
        list(sumo.read(bad))


def test_ingest_writes_mapping_in_metadata(tmp_path, vtypes):
    out = tmp_path / "tracks.parquet"
    stats = ingest([write_xml(tmp_path / "fcd.xml")], "sumo", out, vtypes=vtypes)
    assert stats["rows"] == 6 and stats["tracks"] == 3
    _, meta = read_parquet(out)
    assert recordings(meta)["fcd"].lane_geometry["sumo_vehicle_ids"]["veh2"] == 2
    assert set(meta["inputs"]) == {str(tmp_path / "fcd.xml"), str(vtypes)}
    assert meta["config"]["vtypes"] == str(vtypes)
