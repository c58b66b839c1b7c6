"""highD adapter on the hand-written recordings in tests/data/highd (07: two directions, a truck changing
lane 7 -> 8, a vehicle with no neighbours; 08: one vehicle of class 'Bus')."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import polars as pl
import pytest

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import highd, ingest
from xtrack.pipeline.io import read_parquet, recordings
from xtrack.pipeline.schema import NEIGHBOUR_COLUMNS, TRACKS, RecordingMeta, names, polars_schema

DATA = Path(__file__).parent / "data" / "highd"
N = None
PI = round(math.pi, 9)

# recording, track, frame, t_s, x_m, y_m, vx, vy, ax, ay, length, width, class, lane, driving_dir,
# lane offset (+ right of travel, from the markings: lower lanes centred at 13.75 / 17.25, upper at 2.75 / 6.25;
# the truck's last row lies below the outer lower marking, 19.0, so it has none), 8 neighbours
EXPECTED_07 = [
    ("07", 1, 1, 0.04, 12.0, 16.6, 25.0, 0.0, 0.1, 0.0, 4.0, 2.0, "car", 7, 0.0, -0.65, 2, N, N, N, N, N, N, N),
    ("07", 1, 2, 0.08, 13.0, 16.6, 25.0, 0.0, 0.1, 0.0, 4.0, 2.0, "car", 7, 0.0, -0.65, 2, N, N, N, N, N, N, N),
    ("07", 1, 3, 0.12, 14.0, 16.6, 25.0, 0.0, 0.1, 0.0, 4.0, 2.0, "car", 7, 0.0, -0.65, N, N, N, N, N, 2, N, N),
    ("07", 2, 1, 0.04, 46.0, 16.75, 25.0, 0.0, 0.0, 0.0, 12.0, 2.5, "truck", 7, 0.0, -0.5, N, 1, N, N, N, N, N, N),
    ("07", 2, 2, 0.08, 47.0, 17.75, 25.0, 1.0, 0.0, 0.5, 12.0, 2.5, "truck", 7, 0.0, 0.5, N, 1, N, N, N, N, N, N),
    ("07", 2, 3, 0.12, 48.0, 20.55, 25.0, 2.0, 0.0, 0.5, 12.0, 2.5, "truck", 8, 0.0, N, N, N, N, N, 1, N, N, N),
    ("07", 3, 2, 0.08, 102.25, 5.95, -25.0, 0.0, -0.2, 0.0, 4.5, 1.9, "car", 3, PI, 0.3, N, N, N, N, N, N, N, N),
    ("07", 3, 3, 0.12, 101.25, 5.95, -25.0, 0.0, -0.2, 0.0, 4.5, 1.9, "car", 3, PI, 0.3, N, N, N, N, N, N, N, N),
    ("07", 3, 4, 0.16, 100.25, 5.95, -25.0, 0.0, -0.2, 0.0, 4.5, 1.9, "car", 3, PI, 0.3, N, N, N, N, N, N, N, N),
]


def _rows(df: pl.DataFrame) -> list[tuple]:
    return [tuple(round(v, 9) if isinstance(v, float) else v for v in r) for r in df.iter_rows()]


def test_read_gives_the_hand_computed_rows():
    (df, meta), *rest = list(highd.read(DATA / "07_tracks.csv"))
    assert rest == []
    assert df.schema == pl.Schema(polars_schema(TRACKS))
    assert _rows(df) == EXPECTED_07
    assert meta.recording_id == "07" and meta.frame_rate_hz == 25.0
    assert meta.y_axis_up is False and meta.source_format == "highd"
    geo = meta.lane_geometry
    assert geo["upper_markings"] == [1.0, 4.5, 8.0] and geo["lower_markings"] == [12.0, 15.5, 19.0]
    # one horizontal line per marking from min x (10.0) to max x + width (100 + 4.5)
    assert geo["polylines"][0] == [[10.0, 1.0], [104.5, 1.0]]
    assert [p[0][1] for p in geo["polylines"]] == [1.0, 4.5, 8.0, 12.0, 15.5, 19.0]
    assert highd.scan_meta(DATA / "07_tracks.csv") == [meta]


def test_unknown_class_is_other():
    (df, _), = highd.read(DATA / "08_tracks.csv")
    assert df["vehicle_class"].to_list() == ["other", "other"]
    assert df["x_m"].to_list() == [202.5, 203.7]


def test_discover_file_prefix_and_directory(tmp_path):
    assert highd.discover(DATA / "07_tracks.csv") == [DATA / "07_tracks.csv"]
    assert highd.discover(DATA / "08") == [DATA / "08_tracks.csv"]
    assert highd.discover(DATA) == [DATA / "07_tracks.csv", DATA / "08_tracks.csv"]
    with pytest.raises(InputError, match="no highD recordings"):
        highd.discover(tmp_path)
    with pytest.raises(InputError, match="not found"):
        highd.discover(tmp_path / "99")


def test_ingest_directory_writes_both_recordings_with_metadata(tmp_path):
    out = tmp_path / "tracks.parquet"
    stats = ingest([DATA], "highd", out)
    assert stats == {"rows": 11, "recordings": 2, "tracks": 4, "units": 2}
    df, meta = read_parquet(out)
    assert df.columns == names(TRACKS)
    assert _rows(df.filter(pl.col("recording_id") == "07")) == EXPECTED_07
    assert meta["stage"] == "ingest" and meta["format"] == "highd"
    assert set(recordings(meta)) == {"07", "08"}
    # every one of the six CSVs is hashed
    assert sorted(Path(p).name for p in meta["inputs"]) == sorted(p.name for p in DATA.glob("*.csv"))
    assert df.filter(pl.col("recording_id") == "08")[list(NEIGHBOUR_COLUMNS)].null_count().row(0) == (2,) * 8


def test_workers_do_not_change_the_output(tmp_path):
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    ingest([DATA], "highd", a, workers=1)
    ingest([DATA], "highd", b, workers=2)
    assert a.read_bytes() == b.read_bytes()


def test_duplicate_recording_id_is_rejected(tmp_path):
    for p in DATA.glob("07_*"):
        shutil.copy(p, tmp_path / p.name.replace("07_", "17_"))
    with pytest.raises(InputError, match="recording id '07' was already read"):
        ingest([DATA / "07_tracks.csv", tmp_path], "highd", tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()


def test_three_digit_ids_and_simulation_record_reach_the_metadata(tmp_path):
    """A corpus of > 99 recordings is named 001..NNN; xtrack simulate's NN_simulation.json is carried along."""
    for p in DATA.glob("07_*"):
        text = p.read_text()
        if p.name.endswith("recordingMeta.csv"):
            header, row = text.splitlines()[:2]
            row = ",".join(["107", *row.split(",")[1:]])  # id is the first column
            text = f"{header}\n{row}\n"
        (tmp_path / p.name.replace("07_", "107_")).write_text(text)
    record = {"format": "xtrack-simulation", "config": {"seed": 106, "on_ramp": True}}
    (tmp_path / "107_simulation.json").write_text(json.dumps(record))
    out = tmp_path / "tracks.parquet"
    ingest([tmp_path], "highd", out)
    df, meta = read_parquet(out)
    assert df["recording_id"].unique().to_list() == ["107"]
    rec = recordings(meta)["107"]
    assert rec.attributes == {"simulation": record}
    assert "107_simulation.json" in {Path(p).name for p in meta["inputs"]}  # hashed with the CSVs
    # the hand-written 07 recording has no record, so no attributes
    assert highd.scan_meta(DATA / "07_tracks.csv")[0].attributes == {}
    # metadata written before `attributes` existed reads back with {}
    old = {k: v for k, v in rec.to_json().items() if k != "attributes"}
    assert RecordingMeta.from_json(old).attributes == {}


def test_unreadable_simulation_record_names_the_file(tmp_path):
    for p in DATA.glob("07_*"):
        shutil.copy(p, tmp_path / p.name)
    (tmp_path / "07_simulation.json").write_text("{not json")
    with pytest.raises(InputError, match="07_simulation.json: not a readable JSON"):
        ingest([tmp_path], "highd", tmp_path / "o.parquet")
    assert not (tmp_path / "o.parquet").exists()
