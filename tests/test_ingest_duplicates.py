"""Rows that share a key are refused by every adapter (``ingest.validate.first_duplicate``: the first row, in
source order, whose key another repeats), named in the adapter's own words."""

from __future__ import annotations

import shutil
from pathlib import Path

import polars as pl
import pytest
from test_ingest_commonroad import PATH_A, PATH_B, _obstacle, scene_xml

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import commonroad, highd, sumo
from xtrack.pipeline.ingest.validate import first_duplicate

HIGHD = Path(__file__).parent / "data" / "highd"


def test_first_duplicate_is_the_first_repeated_row_in_source_order():
    df = pl.DataFrame({"id": [3, 1, 2, 1, 3], "t": [0, 0, 0, 0, 1], "v": [10, 11, 12, 13, 14]})
    assert first_duplicate(df, ("id", "t")) == {"id": 1, "t": 0, "v": 11}
    assert first_duplicate(df, ("id",)) == {"id": 3, "t": 0, "v": 10}
    assert first_duplicate(df, ("v",)) is None
    assert first_duplicate(df.head(0), ("id",)) is None


def test_sumo_track_on_one_frame_twice(tmp_path):
    # steps closer than 1e-9 s are one step: dt = 0.04 s, and the third timestep rounds onto frame 1 again
    veh = '<vehicle id="veh1" x="{x}" y="0" angle="90" type="car" speed="30" lane="e_0"/>'
    steps = "".join(f'<timestep time="{t}">{veh.format(x=x)}</timestep>'
                    for t, x in (("0.00", 100.0), ("0.04", 101.2), ("0.0400000001", 101.3)))
    p = tmp_path / "f.xml"
    p.write_text(f"<fcd-export>{steps}</fcd-export>")
    with pytest.raises(InputError, match=r"two timesteps of track 1 fall on frame 1 \(uneven time steps\?\)"):
        list(sumo.read(p))


def test_highd_track_listed_twice(tmp_path):
    for f in HIGHD.glob("07_*"):
        shutil.copy(f, tmp_path / f.name)
    meta = tmp_path / "07_tracksMeta.csv"
    lines = meta.read_text().splitlines()
    meta.write_text("\n".join([*lines, lines[2]]) + "\n")
    second = lines[2].split(",")[0]
    with pytest.raises(InputError, match=f"07_tracksMeta.csv: track id {second} listed twice"):
        list(highd.read(tmp_path / "07_tracks.csv"))


def test_commonroad_obstacle_ids_and_states(tmp_path):
    xml = scene_xml()
    p = tmp_path / "TST_Road-7_2_T-1.xml"
    p.write_text(xml.replace("</commonRoad>", _obstacle(20, PATH_B) + "</commonRoad>"))
    with pytest.raises(InputError, match="duplicate obstacle id"):
        list(commonroad.read(p))
    twice = _obstacle(10, PATH_A).replace("<trajectory>", "<trajectory>" + _state_of(_obstacle(10, PATH_A)))
    p.write_text(xml.replace(_obstacle(10, PATH_A), twice))
    with pytest.raises(InputError, match="an obstacle has two states at the same time step"):
        list(commonroad.read(p))


def _state_of(obstacle: str) -> str:
    """The first trajectory state of an obstacle's XML (to repeat it)."""
    body = obstacle.split("<trajectory>", 1)[1]
    return body[: body.index("</state>") + len("</state>")]
