"""mcap log: exact round trip, Foxglove conventions, predictions, errors (direct and through the CLI)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import schema as S
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.export.mcap import write_mcap
from xtrack.pipeline.ingest import mcap as ml
from xtrack.pipeline.io import write_parquet


def _recording(rec: str, tracks: dict[int, list[int]], rate: float, seed: int) -> pl.DataFrame:
    """Rows of one recording; awkward floats and nulls on purpose (they must survive bit for bit)."""
    rng = np.random.default_rng(seed)
    rows = [(tid, f) for tid, frames in tracks.items() for f in frames]
    n = len(rows)
    vx = rng.normal(20, 5, n).tolist()
    vx[0] = None  # a source without velocity at one sample
    ay = (rng.normal(0, 1, n) * 1e-7).tolist()
    ay[1] = -0.0
    ay[2] = None
    nb = [None if k % 3 else 7 for k in range(n)]
    return S.conform(
        pl.DataFrame(
            {
                S.RECORDING_ID: [rec] * n,
                S.TRACK_ID: [t for t, _ in rows],
                S.FRAME: [f for _, f in rows],
                S.T_S: [f / rate for _, f in rows],
                S.X_M: (rng.normal(0, 100, n) + 0.1 + 0.2).tolist(),
                S.Y_M: rng.normal(0, 1e-300, n).tolist(),
                S.VX_MPS: vx,
                S.VY_MPS: [0.0] * n,
                S.AX_MPS2: rng.normal(0, 3, n).tolist(),
                S.AY_MPS2: ay,
                S.LENGTH_M: [4.5] * n,
                S.WIDTH_M: [1.8] * n,
                S.VEHICLE_CLASS: ["car" if t % 2 else "truck" for t, _ in rows],
                S.LANE_ID: [1 + t % 3 for t, _ in rows],
                S.DRIVING_DIR_RAD: [math.pi / 3] * n,
                **{c: nb for c in S.NEIGHBOUR_COLUMNS[:4]},
                **{c: [None] * n for c in S.NEIGHBOUR_COLUMNS[4:]},
            },
            strict=False,
        ),
        S.TRACKS,
    ).sort(S.RECORDING_ID, S.TRACK_ID, S.FRAME)


@pytest.fixture
def tracks() -> tuple[pl.DataFrame, dict[str, S.RecordingMeta]]:
    a = _recording("rec_a", {3: list(range(0, 6)), 5: list(range(2, 9))}, 10.0, 0)
    b = _recording("rec_b", {1: [0, 1, 2], 8: [1, 2, 3, 4]}, 25.0, 1)
    metas = {
        "rec_a": S.RecordingMeta(
            "rec_a", 10.0, True, "commonroad", {"polylines": [[[0.0, 0.0], [10.0, 5.0]]]}, "g1", "/x/a.xml"
        ),
        "rec_b": S.RecordingMeta(
            "rec_b", 25.0, False, "highd", {"polylines": [], "upper_markings": [1.5, 5.25]}
        ),
    }
    return pl.concat([a, b]), metas


def _bits(df: pl.DataFrame) -> dict:
    return {c: df[c].to_numpy().view(np.int64).tolist() for c in df.columns if df.schema[c] == pl.Float64}


def test_round_trip_is_identical(tmp_path: Path, tracks):
    df, metas = tracks
    out = write_mcap(df, metas, tmp_path / "t.mcap")
    back, back_metas = ml.read_tracks(out)
    assert back.schema == df.schema
    assert back.equals(df, null_equal=True)
    # null masks and float bit patterns (incl. -0.0 and 1e-300-scale values) are identical
    assert {c: back[c].is_null().to_list() for c in df.columns} == {
        c: df[c].is_null().to_list() for c in df.columns
    }
    assert _bits(back.fill_null(0.0)) == _bits(df.fill_null(0.0))
    assert {k: m.to_json() for k, m in back_metas.items()} == {k: m.to_json() for k, m in metas.items()}
    # the ingest adapter yields one frame per recording, in message order (the dispatcher sorts)
    parts = list(ml.read(out))
    assert [m.recording_id for _, m in parts] == ["rec_a", "rec_b"]
    assert pl.concat([p for p, _ in parts]).sort("recording_id", "track_id", "frame").equals(df, null_equal=True)


def test_deterministic_bytes(tmp_path: Path, tracks):
    df, metas = tracks
    a = write_mcap(df, metas, tmp_path / "a.mcap").read_bytes()
    b = write_mcap(df.sample(fraction=1.0, shuffle=True, seed=3), metas, tmp_path / "b.mcap").read_bytes()
    assert a == b


def test_layout_schemas_encodings_and_order(tmp_path: Path, tracks):
    df, metas = tracks
    out = write_mcap(df, metas, tmp_path / "t.mcap")
    with open(out, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert {ci.compression for ci in s.chunk_indexes} == {"zstd"}
        schemas = {x.name: x for x in s.schemas.values()}
        assert set(schemas) == {"xtrack.TrackFrame", "foxglove.SceneUpdate"}
        for x in schemas.values():
            assert x.encoding == "jsonschema"
            assert json.loads(x.data)["type"] == "object"
        topics = {c.topic: (c.message_encoding, s.schemas[c.schema_id].name) for c in s.channels.values()}
        assert topics == {
            "/tracks/rec_a": ("json", "xtrack.TrackFrame"),
            "/tracks/rec_b": ("json", "xtrack.TrackFrame"),
            "/scene/rec_a": ("json", "foxglove.SceneUpdate"),
            "/scene/rec_b": ("json", "foxglove.SceneUpdate"),
        }
        counts = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
        assert counts["/tracks/rec_a"] == 9  # frames 0..8
        assert counts["/tracks/rec_b"] == 5  # frames 0..4
        assert counts["/scene/rec_a"] == 9 + 1  # + the lanes entity
        msgs = list(r.iter_messages(log_time_order=False))
        times = [m.log_time for _, _, m in msgs]
        assert times == sorted(times)  # the file itself is time ordered
        meta_names = sorted(m.name for m in r.iter_metadata())
        assert meta_names == ["xtrack", "xtrack.recording", "xtrack.recording"]
        tr = [json.loads(m.data) for _, c, m in msgs if c.topic == "/tracks/rec_b"]
        assert [(t["frame"], t["t_s"]) for t in tr] == [(f, f / 25.0) for f in range(5)]
        assert [m.log_time for _, c, m in msgs if c.topic == "/tracks/rec_b"] == [
            f * 40_000_000 for f in range(5)
        ]
        assert [[o[S.TRACK_ID] for o in t["objects"]] for t in tr] == [[1], [1, 8], [1, 8], [8], [8]]
        assert set(tr[0]["objects"][0]) == {c.name for c in S.TRACKS} - {S.RECORDING_ID, S.FRAME, S.T_S}


def _scene(out: Path, topic: str) -> list[tuple[int, dict]]:
    with open(out, "rb") as f:
        return [(m.log_time, json.loads(m.data)) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def test_scene_cubes(tmp_path: Path, tracks):
    df, metas = tracks
    # one moving vehicle (3, 4) m/s and one stopped vehicle at frame 1 of rec_b
    df = df.with_columns(
        pl.when(pl.col(S.RECORDING_ID) == "rec_b")
        .then(pl.when(pl.col(S.TRACK_ID) == 1).then(3.0).otherwise(0.1))
        .otherwise(pl.col(S.VX_MPS))
        .alias(S.VX_MPS),
        pl.when((pl.col(S.RECORDING_ID) == "rec_b") & (pl.col(S.TRACK_ID) == 1))
        .then(4.0)
        .otherwise(pl.col(S.VY_MPS))
        .alias(S.VY_MPS),
    )
    out = write_mcap(df, metas, tmp_path / "t.mcap")
    scene = _scene(out, "/scene/rec_b")
    assert scene[0][1]["entities"][0]["id"] == "lanes"
    t, msg = scene[2]  # frame 1: vehicles 1 and 8
    assert t == 40_000_000
    (ent,) = msg["entities"]
    assert ent["id"] == "vehicles" and ent["frame_id"] == "map"
    assert ent["timestamp"] == {"sec": 0, "nsec": 40_000_000}
    c1, c8 = ent["cubes"]
    yaw = math.atan2(4.0, 3.0)
    assert c1["pose"]["orientation"] == pytest.approx(
        {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}
    )
    row = df.filter(
        (pl.col(S.RECORDING_ID) == "rec_b") & (pl.col(S.TRACK_ID) == 1) & (pl.col(S.FRAME) == 1)
    ).row(0, named=True)
    assert c1["pose"]["position"] == {"x": row[S.X_M], "y": row[S.Y_M], "z": 0.75}
    assert c1["size"] == {"x": 4.5, "y": 1.8, "z": 1.5}
    # below 0.5 m/s the cube takes the road direction (pi/3)
    assert c8["pose"]["orientation"]["z"] == pytest.approx(math.sin(math.pi / 6))
    assert (c1["color"]["r"], c8["color"]["r"]) == (0.2, 1.0)  # track 1 is a car (blue), 8 a truck (orange)
    lanes = _scene(out, "/scene/rec_a")[0][1]["entities"][0]["lines"]
    assert [(p["x"], p["y"]) for p in lanes[0]["points"]] == [(0.0, 0.0), (10.0, 5.0)]
    assert lanes[0]["type"] == 0


#: modes and their probabilities per model: "xtrack" is multi-modal (two modes), "cv" single-mode
MODE_PROBS = {"xtrack": (0.75, 0.25), "cv": (1.0,)}


def _predictions() -> pl.DataFrame:
    rows = []
    for model, probs in MODE_PROBS.items():
        for tid, t0 in ((3, 2), (5, 4)):
            for mode, p in enumerate(probs):
                for step in (1, 2, 3):
                    rows.append(
                        (
                            "rec_a",
                            tid,
                            t0,
                            mode,
                            p,
                            step,
                            t0 + step,
                            step * 0.1,
                            1.0 / 3 + step,
                            -2.5 * step + mode,
                            step * 1.1,
                            0.01 * step,
                            model,
                        )
                    )
    return S.conform(
        pl.DataFrame(rows, schema=S.names(S.PREDICTIONS), orient="row"), S.PREDICTIONS
    ).with_columns(pl.lit(0.25).alias(S.A_LON_MPS2))


def test_predictions_round_trip_and_lines(tmp_path: Path, tracks):
    df, metas = tracks
    pred = _predictions().sample(fraction=1.0, shuffle=True, seed=3)  # the writer sorts
    out = write_mcap(df, metas, tmp_path / "p.mcap", predictions=pred)
    back = ml.read_predictions(out)
    assert back.columns == S.names(S.PREDICTIONS) + [S.A_LON_MPS2]
    keys = (S.MODEL, S.RECORDING_ID, S.TRACK_ID, S.T0_FRAME, S.MODE, S.STEP)
    want = pred.sort(*keys)
    for c in (S.X_M, S.Y_M, S.X_LOCAL_M, S.Y_LOCAL_M, S.T_S, S.A_LON_MPS2, S.MODE_PROB):
        np.testing.assert_allclose(back[c].to_numpy(), want[c].to_numpy(), atol=1e-6, rtol=0)
    assert back.select(*keys, S.FRAME).equals(want.select(*keys, S.FRAME))
    # tracks still read back exactly with predictions present
    assert ml.read_tracks(out)[0].equals(df, null_equal=True)

    lines = _scene(out, "/predictions/cv")
    assert [t for t, _ in lines] == [200_000_000, 400_000_000]  # t0 frames 2 and 4 at 10 Hz
    (ent,) = lines[0][1]["entities"]
    assert ent["id"] == "rec_a/3"
    assert ent["lifetime"] == {"sec": 0, "nsec": 300_000_000}
    (line,) = ent["lines"]  # single-mode: one opaque line, as before modes existed
    assert line["type"] == 0  # LINE_STRIP
    assert [(p["x"], p["y"]) for p in line["points"]] == [(1.0 / 3 + s, -2.5 * s) for s in (1, 2, 3)]
    assert (line["color"]["a"], line["thickness"]) == (1.0, pytest.approx(0.3))
    # the multi-modal model: one line per mode, opacity and thickness from its probability
    (ent,) = _scene(out, "/predictions/xtrack")[0][1]["entities"]
    assert [(p["x"], p["y"]) for p in ent["lines"][1]["points"]] == [(1.0 / 3 + s, -2.5 * s + 1) for s in (1, 2, 3)]
    assert [ln["color"]["a"] for ln in ent["lines"]] == [pytest.approx(0.25 + 0.75 * p) for p in MODE_PROBS["xtrack"]]
    assert [ln["thickness"] for ln in ent["lines"]] == [pytest.approx(0.1 + 0.2 * p) for p in MODE_PROBS["xtrack"]]
    with open(out, "rb") as f:
        s = make_reader(f).get_summary()
        assert {c.topic for c in s.channels.values()} >= {
            "/predictions/xtrack",
            "/predictions/cv",
            "/predictions_raw/cv",
        }
        assert all(
            s.schemas[c.schema_id].name == "foxglove.SceneUpdate"
            for c in s.channels.values()
            if c.topic.startswith("/predictions/")
        )


def test_no_predictions_reads_empty(tmp_path: Path, tracks):
    out = write_mcap(*tracks, tmp_path / "t.mcap")
    p = ml.read_predictions(out)
    assert p.height == 0 and p.columns == S.names(S.PREDICTIONS)


@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_file_is_an_input_error(tmp_path: Path, tracks, keep: float):
    out = write_mcap(*tracks, tmp_path / "t.mcap")
    data = out.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match="truncated or corrupt mcap") as e:
        ml.read_tracks(cut)
    assert str(cut) in str(e.value)


def test_mcap_without_tracks_is_an_input_error(tmp_path: Path):
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foo.Bar", "jsonschema", b'{"type":"object"}')
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    with pytest.raises(InputError, match="no /tracks messages"):
        ml.read_tracks(p)


def test_write_errors(tmp_path: Path, tracks):
    df, metas = tracks
    with pytest.raises(InputError, match="no recording metadata for 'rec_b'"):
        write_mcap(df, {"rec_a": metas["rec_a"]}, tmp_path / "x.mcap")
    bad = df.with_columns(
        pl.when(pl.col(S.TRACK_ID) == 5).then(pl.col(S.T_S) + 0.01).otherwise(pl.col(S.T_S)).alias(S.T_S)
    )
    with pytest.raises(InputError, match="t_s differs"):
        write_mcap(bad, metas, tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()


# ----------------------------------------------------------------------------------------------------
# CLI: export-mcap -> ingest --format mcap
RUNNER = CliRunner(env={"COLUMNS": "300"})


def _tracks_parquet(tmp_path: Path, tracks) -> Path:
    df, metas = tracks
    return write_parquet(
        df,
        tmp_path / "tracks.parquet",
        {"stage": "ingest", "recordings": {k: m.to_json() for k, m in metas.items()}},
    )


def test_cli_round_trip(tmp_path: Path, tracks):
    src = _tracks_parquet(tmp_path, tracks)
    pq = write_parquet(_predictions(), tmp_path / "pred.parquet", {"stage": "predict"})
    res = RUNNER.invoke(
        app, ["export-mcap", str(src), "--predictions", str(pq), "--out", str(tmp_path / "t.mcap")]
    )
    assert res.exit_code == 0, res.output
    res = RUNNER.invoke(
        app, ["ingest", str(tmp_path / "t.mcap"), "--format", "mcap", "--out", str(tmp_path / "back.parquet")]
    )
    assert res.exit_code == 0, res.output
    back = pl.read_parquet(tmp_path / "back.parquet")
    assert back.equals(tracks[0], null_equal=True)
    assert ml.read_predictions(tmp_path / "t.mcap").height == _predictions().height


def test_cli_truncated_exits_2_without_output(tmp_path: Path, tracks):
    src = _tracks_parquet(tmp_path, tracks)
    assert RUNNER.invoke(app, ["export-mcap", str(src), "--out", str(tmp_path / "t.mcap")]).exit_code == 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((tmp_path / "t.mcap").read_bytes()[:-300])
    res = RUNNER.invoke(app, ["ingest", str(cut), "--format", "mcap", "--out", str(tmp_path / "o.parquet")])
    assert res.exit_code == 2
    assert "truncated or corrupt mcap" in res.output and str(cut) in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "o.parquet").exists()


def test_cli_export_rejects_non_tracks(tmp_path: Path):
    p = write_parquet(pl.DataFrame({"a": [1]}), tmp_path / "x.parquet", {})
    res = RUNNER.invoke(app, ["export-mcap", str(p), "--out", str(tmp_path / "t.mcap")])
    assert res.exit_code == 2 and "missing column(s)" in res.output
    assert not (tmp_path / "t.mcap").exists()
