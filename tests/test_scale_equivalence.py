"""The optimised ingest + derive path equals a straightforward reference computation and the tables the
pre-optimisation code produced.

Fixture: ``write_corpus`` writes four format-exact highD recordings (the full 25-column ``tracks.csv``,
``tracksMeta.csv`` and ``recordingMeta.csv`` headers) from a fixed numpy seed: 25 Hz and 10 Hz
recordings, both driving directions, cars/trucks/a motorcycle, zero and non-zero neighbour ids, a track
with a frame gap (two segments), short tracks (3 frames: too short -> null; 7 frames: lowered window), a
vehicle that stops (standstill heading hold) and one recording whose ids are not in ascending order.

References:

* ``reference_tracks``: plain ``polars.read_csv`` of every recording, centre ``(x + width/2, y + height/2)``,
  ``t_s = frame / frameRate``, class and direction mapped, neighbour ``0 -> null``.
* ``reference_derived``: a loop over tracks and their contiguous segments with
  ``scipy.signal.savgol_filter(mode="interp")`` and the formulas of ``pipeline/derive.py``'s docstring.
* ``tests/data/scale_equivalence/derived_ref.parquet``: ``xtrack ingest`` + ``xtrack derive`` of
  ``write_corpus(dir)`` by the code before the scale optimisation (commit 11b4edc); regenerate only if the
  documented behaviour changes (``python tests/test_scale_equivalence.py OUT_DIR``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from scipy.signal import savgol_filter

from xtrack.pipeline import schema
from xtrack.pipeline.derive import DeriveConfig, derive, min_window, window_samples
from xtrack.pipeline.ingest import ingest
from xtrack.pipeline.io import read_meta, read_parquet, read_recording

REF = Path(__file__).parent / "data" / "scale_equivalence" / "derived_ref.parquet"
#: the derive config the frozen reference was made with (the default window was then a fixed 0.5 s)
LEGACY = DeriveConfig(window_s=0.5)

TRACKS_HEADER = (
    "frame,id,x,y,width,height,xVelocity,yVelocity,xAcceleration,yAcceleration,frontSightDistance,"
    "backSightDistance,dhw,thw,ttc,precedingXVelocity,precedingId,followingId,leftPrecedingId,"
    "leftAlongsideId,leftFollowingId,rightPrecedingId,rightAlongsideId,rightFollowingId,laneId"
)
TRACKS_META_HEADER = (
    "id,width,height,initialFrame,finalFrame,numFrames,class,drivingDirection,traveledDistance,"
    "minXVelocity,maxXVelocity,meanXVelocity,minDHW,minTHW,minTTC,numLaneChanges"
)
RECORDING_META_HEADER = (
    "id,frameRate,locationId,speedLimit,month,weekDay,startTime,duration,totalDrivenDistance,"
    "totalDrivenTime,numVehicles,numCars,numTrucks,upperLaneMarkings,lowerLaneMarkings"
)
NEIGHBOURS = ("precedingId", "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId",
              "rightPrecedingId", "rightAlongsideId", "rightFollowingId")
#: recording id -> frame rate (Hz); recording 3 lists its tracks in descending id order
RECORDINGS = {1: 25.0, 2: 25.0, 3: 25.0, 4: 10.0}


def _track(rng: np.random.Generator, tid: int, rate: float, kind: str) -> tuple[np.ndarray, dict]:
    """(frames, columns) of one vehicle: noisy smooth motion at 3-decimal CSV precision."""
    n = {"short3": 3, "short7": 7}.get(kind, int(rng.integers(60, 140)))
    frames = np.arange(1, n + 1) + int(rng.integers(0, 40))
    if kind == "gap":  # frames jump by 3 after the 40th sample: two segments
        frames = np.concatenate([frames[:40], frames[40:] + 2])
    t = frames / rate
    direction = 2 if tid % 2 else 1
    sign = 1.0 if direction == 2 else -1.0
    v0 = float(rng.uniform(18.0, 32.0))
    if kind == "stop":  # decelerates to a standstill, waits, then pulls away
        tt = t - t[0]
        v = np.clip(v0 * (1 - tt / 1.5), 0.0, None) + np.clip(tt - 2.5, 0.0, None) * 2.0
    else:
        v = v0 + 1.5 * np.sin(0.7 * t + tid)
    x = float(rng.uniform(20.0, 300.0)) + sign * np.cumsum(v) / rate
    lane_y = 24.0 if direction == 2 else 10.0
    y = lane_y + 1.2 * np.tanh((t - t.mean()) * 1.3) * (kind == "lane_change") + 0.05 * np.sin(2.0 * t)
    x = x + rng.normal(0.0, 0.02, n)
    y = y + rng.normal(0.0, 0.02, n)
    width, height = (12.5, 2.5) if kind == "truck" else (4.4, 1.9)
    cols = {
        "x": x, "y": y, "width": np.full(n, width), "height": np.full(n, height),
        "xVelocity": sign * v, "yVelocity": np.gradient(y) * rate,
        "xAcceleration": sign * np.gradient(v) * rate, "yAcceleration": rng.normal(0.0, 0.05, n),
    }
    for i, c in enumerate(NEIGHBOURS):  # some neighbours present, some 0 (= none)
        cols[c] = np.where(rng.random(n) < 0.4, 0, tid + 1 + i).astype(np.int64)
    cols["laneId"] = np.where(y > (lane_y + 0.6), 1, 0) + (6 if direction == 2 else 2)
    meta = {"width": width, "height": height, "class": {"truck": "Truck", "moto": "Motorcycle"}.get(kind, "Car"),
            "drivingDirection": direction, "n": n, "first": int(frames[0]), "last": int(frames[-1])}
    return frames, {**cols, "_meta": meta}


def write_corpus(root: Path, seed: int = 7) -> Path:
    """Write the four recordings (``NN_tracks.csv`` + ``NN_tracksMeta.csv`` + ``NN_recordingMeta.csv``)."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    kinds = ["car", "truck", "gap", "short3", "car", "stop", "short7", "lane_change", "moto", "car"]
    for rec, rate in RECORDINGS.items():
        ids = list(range(1, len(kinds) + 1))
        order = ids[::-1] if rec == 3 else ids
        lines, meta_lines = [TRACKS_HEADER], [TRACKS_META_HEADER]
        tracks = {tid: _track(rng, tid, rate, kinds[(tid + rec) % len(kinds)]) for tid in ids}
        for tid in order:
            frames, c = tracks[tid]
            for i, f in enumerate(frames):
                vals = [c[k][i] for k in ("x", "y", "width", "height", "xVelocity", "yVelocity",
                                          "xAcceleration", "yAcceleration")]
                lines.append(
                    f"{f},{tid}," + ",".join(f"{v:.3f}" for v in vals) + ",50.000,50.000,0.000,0.000,0.000,0.000,"
                    + ",".join(str(int(c[k][i])) for k in NEIGHBOURS) + f",{int(c['laneId'][i])}"
                )
        for tid in ids:
            m = tracks[tid][1]["_meta"]
            meta_lines.append(f"{tid},{m['width']:.3f},{m['height']:.3f},{m['first']},{m['last']},{m['n']},"
                              f"{m['class']},{m['drivingDirection']},100.000,20.000,30.000,25.000,-1,-1,-1,0")
        rid = f"{rec:02d}"
        (root / f"{rid}_tracks.csv").write_text("\n".join(lines) + "\n")
        (root / f"{rid}_tracksMeta.csv").write_text("\n".join(meta_lines) + "\n")
        (root / f"{rid}_recordingMeta.csv").write_text(
            RECORDING_META_HEADER + "\n"
            + f"{rec},{rate:g},2,36.110,01,Tue,08:00,900.000,1000.000,100.000,10,8,2,"
            + "8.00;11.50;15.00,23.00;26.50;30.00\n"
        )
    return root


# ----------------------------------------------------------------------------------------------------
# Reference computations (deliberately plain: one read_csv per file, a loop over tracks).
def reference_tracks(root: Path) -> pl.DataFrame:
    parts = []
    for rec, rate in RECORDINGS.items():
        rid = f"{rec:02d}"
        raw = pl.read_csv(root / f"{rid}_tracks.csv")
        tm = pl.read_csv(root / f"{rid}_tracksMeta.csv")
        cls = dict(zip(tm["id"], tm["class"]))
        ddir = dict(zip(tm["id"], tm["drivingDirection"]))
        raw = raw.with_columns(
            pl.col("id").replace_strict({k: {"Car": "car", "Truck": "truck"}.get(v, "other") for k, v in cls.items()},
                                        return_dtype=pl.String).alias("cls"),
            pl.col("id").replace_strict({k: math.pi if v == 1 else 0.0 for k, v in ddir.items()},
                                        return_dtype=pl.Float64).alias("dd"),
        ).sort("id", maintain_order=True)
        parts.append(pl.DataFrame({
            schema.RECORDING_ID: [rid] * raw.height,
            schema.TRACK_ID: raw["id"],
            schema.FRAME: raw["frame"],
            schema.T_S: raw["frame"] / rate,
            schema.X_M: raw["x"] + raw["width"] / 2,
            schema.Y_M: raw["y"] + raw["height"] / 2,
            schema.VX_MPS: raw["xVelocity"],
            schema.VY_MPS: raw["yVelocity"],
            schema.AX_MPS2: raw["xAcceleration"],
            schema.AY_MPS2: raw["yAcceleration"],
            schema.LENGTH_M: raw["width"],
            schema.WIDTH_M: raw["height"],
            schema.VEHICLE_CLASS: raw["cls"],
            schema.LANE_ID: raw["laneId"],
            schema.DRIVING_DIR_RAD: raw["dd"],
            schema.LANE_OFFSET_M: _lane_offsets(root / f"{rid}_recordingMeta.csv", raw),
            **{dst: raw[src].replace(0, None) for src, dst in zip(NEIGHBOURS, schema.NEIGHBOUR_COLUMNS)},
        }))
    return schema.conform(pl.concat(parts), schema.TRACKS)


def _lane_offsets(rec_meta: Path, raw: pl.DataFrame) -> pl.Series:
    """Offset from the lane centre, + right of travel, lane by lane: the lower carriageway travels +x with
    image y down (right = +y), the upper one -x (right = -y); null outside the markings."""
    rm = pl.read_csv(rec_meta).row(0, named=True)
    y = (raw["y"] + raw["height"] / 2).to_numpy()
    upper = (raw["dd"] != 0.0).to_numpy()
    out = np.full(y.size, np.nan)
    for key, on, sign in (("upperLaneMarkings", upper, -1.0), ("lowerLaneMarkings", ~upper, 1.0)):
        marks = sorted(float(v) for v in str(rm[key]).split(";"))
        for lo, hi in zip(marks[:-1], marks[1:]):
            inside = on & (y >= lo) & (y < hi)
            out[inside] = sign * (y[inside] - (lo + hi) / 2)
    return pl.Series(out).fill_nan(None)


def _segment_derivatives(x: np.ndarray, w: int, dt: float) -> list[np.ndarray]:
    """SG value, first and second derivative of one segment (scipy, interp edges), positions centred
    on their mean first so the fit is well conditioned."""
    m = x.mean()
    return [savgol_filter(x - m, w, 2, deriv=d, delta=dt, mode="interp") + (m if d == 0 else 0.0)
            for d in range(3)]


def reference_derived(tracks: pl.DataFrame, cfg: DeriveConfig = LEGACY) -> pl.DataFrame:
    out = []
    for (rid, _tid), g in tracks.group_by(schema.RECORDING_ID, schema.TRACK_ID, maintain_order=True):
        rate = RECORDINGS[int(rid)]
        dt = 1.0 / rate
        w_full = window_samples(cfg.window_s, rate, 2)
        frame = g[schema.FRAME].to_numpy()
        cut = np.flatnonzero(np.diff(frame) != 1) + 1
        n = g.height
        res = {k: np.full(n, np.nan) for k in ("vx", "vy", "ax", "ay", "speed", "heading", "a_lon", "yaw")}
        for seg in np.split(np.arange(n), cut):
            w = min(w_full, seg.size if seg.size % 2 else seg.size - 1)
            if w < min_window(2):
                continue
            _, vx, ax = _segment_derivatives(g[schema.X_M].to_numpy()[seg], w, dt)
            _, vy, ay = _segment_derivatives(g[schema.Y_M].to_numpy()[seg], w, dt)
            speed = np.hypot(vx, vy)
            moving = speed >= cfg.standstill_mps
            heading = np.arctan2(vy, vx)
            road = g[schema.DRIVING_DIR_RAD][int(seg[0])]
            held = heading.copy()
            for i in range(seg.size):  # last moving sample of the segment, else the next one, else road
                if not moving[i]:
                    before = np.flatnonzero(moving[:i])
                    after = np.flatnonzero(moving[i:])
                    held[i] = heading[before[-1]] if before.size else (
                        heading[i + after[0]] if after.size else road)
            held = np.where(held <= -np.pi, held + 2 * np.pi, held)  # atan2 gives [-pi, pi]; keep (-pi, pi]
            a_lon = np.where(moving, (vx * ax + vy * ay) / np.where(moving, speed, 1.0),
                             ax * np.cos(held) + ay * np.sin(held))
            yaw = np.where(moving, (vx * ay - vy * ax) / np.where(moving, speed, 1.0) ** 2, 0.0)
            for k, v in zip(res, (vx, vy, ax, ay, speed, held, a_lon, yaw)):
                res[k][seg] = v
        exceeds = (np.abs(res["a_lon"]) > schema.A_LON_MAX_MPS2) | (np.abs(res["yaw"]) > schema.YAW_RATE_MAX_RPS)
        cols = dict(zip((schema.VX_MPS, schema.VY_MPS, schema.AX_MPS2, schema.AY_MPS2, schema.SPEED_MPS,
                         schema.HEADING_RAD, schema.A_LON_MPS2, schema.YAW_RATE_RPS), res.values()))
        out.append(g.with_columns(
            *[pl.Series(k, v).fill_nan(None) for k, v in cols.items()],
            pl.Series(schema.EXCEEDS_BOUNDS, np.nan_to_num(exceeds, nan=0).astype(bool)),
        ))
    return schema.conform(pl.concat(out), schema.DERIVED)


def assert_tables_equal(got: pl.DataFrame, want: pl.DataFrame, tol: float = 1e-9, angles: bool = False) -> None:
    """Same columns, dtypes, row order, nulls; non-float columns exact, floats to ``tol`` (abs + rel).

    ``angles``: compare ``heading_rad`` modulo 2 pi (an independent computation may land a heading of
    exactly +-pi on the other side of the wrap)."""
    assert got.columns == want.columns
    assert got.schema == want.schema
    assert got.height == want.height
    for c in got.columns:
        a, b = got[c], want[c]
        assert a.is_null().to_list() == b.is_null().to_list(), c
        if a.dtype == pl.Float64:
            x, y = a.drop_nulls().to_numpy(), b.drop_nulls().to_numpy()
            if angles and c == schema.HEADING_RAD:
                x, y = np.angle(np.exp(1j * (x - y))), np.zeros_like(y)
            np.testing.assert_allclose(x, y, rtol=tol, atol=tol, err_msg=c)
        else:
            assert a.to_list() == b.to_list(), c


# ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    return write_corpus(tmp_path_factory.mktemp("corpus"))


@pytest.fixture(scope="module")
def chain(corpus, tmp_path_factory) -> dict:
    """ingest + derive with 1 and 2 workers."""
    out = {}
    for w in (1, 2):
        # same file names in both runs: the input hash in derived's metadata includes the name
        d = tmp_path_factory.mktemp(f"workers{w}")
        t, dv = d / "tracks.parquet", d / "derived.parquet"
        out[f"ingest{w}"] = ingest([corpus], "highd", t, workers=w)
        out[f"derive{w}"] = derive(t, dv, LEGACY, workers=w)
        out[f"tracks{w}"], out[f"derived{w}"] = t, dv
    return out


def test_ingest_equals_plain_polars_reference(corpus, chain):
    want = reference_tracks(corpus)
    for w in (1, 2):
        got, meta = read_parquet(chain[f"tracks{w}"])
        assert_tables_equal(got, want)
        assert chain[f"ingest{w}"] == {"rows": want.height, "recordings": 4, "tracks": 40, "units": 4}
        # recording metadata: lane lines span min x .. max (x + width) of the raw CSV
        for rid, rec in meta["recordings"].items():
            raw = pl.read_csv(corpus / f"{rid}_tracks.csv")
            (x0, _), (x1, _) = rec["lane_geometry"]["polylines"][0]
            assert (x0, x1) == (raw["x"].min(), (raw["x"] + raw["width"]).max())
            assert rec["frame_rate_hz"] == RECORDINGS[int(rid)]
            assert rec["lane_geometry"]["lower_markings"] == [23.0, 26.5, 30.0]
        assert sorted(meta["inputs"]) == sorted(str(p) for p in corpus.glob("*.csv"))


def test_derive_equals_scipy_reference(corpus, chain):
    want = reference_derived(reference_tracks(corpus))
    got, _ = read_parquet(chain["derived1"])
    assert_tables_equal(got, want, angles=True)
    # the fixture reaches every branch: nulls (3-frame tracks), standstill, bounds flags, a gap
    assert got[schema.SPEED_MPS].null_count() == 4 * 3
    assert (got[schema.SPEED_MPS] < 0.5).sum() > 20 and got[schema.EXCEEDS_BOUNDS].sum() > 0
    assert chain["derive1"]["total"]["segments"] == 40 + 4


def test_derive_equals_pre_optimisation_output(chain):
    want, want_meta = read_parquet(REF)
    got, got_meta = read_parquet(chain["derived1"])
    # lane_offset_m came later: compare every column the reference has (the offset is checked against
    # its own reference in test_ingest_equals_plain_polars_reference)
    assert_tables_equal(got.select(want.columns), want)

    def recs(meta: dict) -> dict:  # source_path names the (temporary) corpus folder
        # read through RecordingMeta: the reference predates `attributes`, which reads back as {}
        out = {k: schema.RecordingMeta.from_json(v).to_json() for k, v in meta["recordings"].items()}
        return {k: {**v, "source_path": Path(v["source_path"]).name} for k, v in out.items()}

    assert recs(got_meta) == recs(want_meta)
    legacy_keys = set(want_meta["config"])  # the config gained the noise-bound fields since
    assert {k: got_meta["config"][k] for k in legacy_keys} == want_meta["config"]


def test_workers_give_byte_identical_artifacts(chain):
    assert chain["tracks1"].read_bytes() == chain["tracks2"].read_bytes()
    assert chain["derived1"].read_bytes() == chain["derived2"].read_bytes()
    assert chain["ingest1"] == chain["ingest2"] and chain["derive1"] == chain["derive2"]
    assert read_meta(chain["derived1"])["inputs"]["tracks"] == read_meta(chain["derived2"])["inputs"]["tracks"]


def test_read_recording_gives_each_recordings_rows_sorted(chain):
    full, _ = read_parquet(chain["derived1"])
    for rid in ("01", "03", "04"):
        part = read_recording(chain["derived1"], rid, [schema.TRACK_ID, schema.FRAME, schema.X_M])
        want = full.filter(pl.col(schema.RECORDING_ID) == rid).select(part.columns)
        assert part.equals(want)
        assert part[schema.TRACK_ID].is_sorted()


def test_hash_file_is_blake2b_of_name_and_bytes_whatever_the_window(tmp_path, monkeypatch):
    # inputs' hashes in the metadata must not change with how hash_file reads (small reads / mmap windows)
    import hashlib
    import mmap

    from xtrack.pipeline import io

    data = np.random.default_rng(0).bytes(3 * (1 << 20) + 12345)
    f = tmp_path / "big.bin"
    f.write_bytes(data)
    want = hashlib.blake2b(b"big.bin" + data, digest_size=16).hexdigest()
    assert io.hash_file(f) == want
    monkeypatch.setattr(io.hashing, "_HASH_WINDOW", 3 * mmap.ALLOCATIONGRANULARITY)  # many windows, a partial last
    assert io.hash_file(f) == want
    small = tmp_path / "small.txt"
    small.write_bytes(b"id,frameRate\n1,25\n")
    assert io.hash_file(small) == hashlib.blake2b(b"small.txt" + b"id,frameRate\n1,25\n", digest_size=16).hexdigest()


def _pool_threads(i: int) -> tuple[int, pl.DataFrame]:
    """(polars threads of this worker, a small frame) -- a job for map_ordered' pool."""
    return pl.thread_pool_size(), pl.DataFrame({"i": [i] * 3, "x": [0.5, None, 2.0]})


def test_pool_workers_get_their_share_of_threads_and_frames_come_back(tmp_path):
    import os

    from xtrack.pipeline.runner import map_ordered

    if "POLARS_MAX_THREADS" in os.environ:
        pytest.skip("POLARS_MAX_THREADS is set by the caller (it then applies to the workers unchanged)")
    res = list(map_ordered(_pool_threads, [(i,) for i in range(5)], 2, "test"))
    assert [r[0] for r in res] == [max(1, (os.cpu_count() or 1) // 2)] * 5
    assert [r[1]["i"].to_list() for r in res] == [[i] * 3 for i in range(5)]  # job order, via spool files
    assert all(r[1]["x"].to_list() == [0.5, None, 2.0] for r in res)
    assert "POLARS_MAX_THREADS" not in os.environ  # restored once the pool is gone


def test_stream_writer_deferred_metadata_and_chunking(tmp_path):
    import pyarrow as pa

    from xtrack.pipeline.io import ParquetStreamWriter

    df = pl.DataFrame({schema.RECORDING_ID: ["01"] * 4, schema.X_M: [0.5, 1.5, None, 3.0], "k": [1, 1, 2, 2]})
    one = tmp_path / "one.parquet"
    recs = {"01": schema.RecordingMeta("01", 25.0, False, "t").to_json()}  # (read_meta checks recordings)
    with ParquetStreamWriter(one, None) as w:  # deferred: metadata given after the rows
        w.write(df)
        w.set_meta({"stage": "t", "recordings": recs})
    back, meta = read_parquet(one)
    assert back.equals(df, null_equal=True) and meta == {"stage": "t", "recordings": recs}
    # the same rows in other chunks (as a worker's spool file gives them) write the same bytes
    two = tmp_path / "two.parquet"
    with ParquetStreamWriter(two, None) as w:
        w.write(pa.concat_tables([df.slice(0, 1).to_arrow(), df.slice(1, 3).to_arrow()]))
        w.set_meta({"stage": "t", "recordings": recs})
    assert one.read_bytes() == two.read_bytes()
    # metadata given up front is final once rows were written; deferred metadata must be given
    with pytest.raises(RuntimeError), ParquetStreamWriter(tmp_path / "x.parquet", {"a": 1}) as w:
        w.write(df)
        w.set_meta({"a": 2})
    with pytest.raises(RuntimeError), ParquetStreamWriter(tmp_path / "y.parquet", None) as w:
        w.write(df)
    assert not (tmp_path / "x.parquet").exists() and not (tmp_path / "y.parquet").exists()


def main(out: Path) -> None:
    """Regenerate the reference: corpus, tracks.parquet and derived.parquet under ``out``."""
    corpus = write_corpus(out / "corpus")
    ingest([corpus], "highd", out / "tracks.parquet")
    derive(out / "tracks.parquet", out / "derived_ref.parquet", LEGACY)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
