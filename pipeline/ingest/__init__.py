"""Ingest dispatcher: source files of one format -> one canonical ``tracks.parquet`` (``schema.TRACKS``).

One adapter module per source format (``FORMATS``), imported lazily by name, each with

    discover(source: Path) -> list[Path]                                   # units under a file/dir argument
    read(unit: Path, **opts) -> Iterator[tuple[pl.DataFrame, RecordingMeta]]

and optionally

    scan_meta(unit: Path, **opts) -> list[RecordingMeta]   # the metas ``read`` yields, cheaply
    input_files(unit: Path, **opts) -> list[Path]          # every file the unit reads (for content hashes)

Every unit is read once: one job per unit hashes its input files, reads and validates its frames; the
parent appends them in unit order to one Parquet stream (one recording in memory per worker) and writes
the ``recordings``/``inputs`` metadata into the file's footer when the last unit is done
(``ParquetStreamWriter`` with deferred metadata), so no second pass over the sources is needed to know the
metadata up front. (``scan_meta`` stays part of an adapter's contract for callers who want the metadata
cheaply, but ingest does not need it.)

``workers > 1`` reads units in a process pool (``pipeline.runner.map_ordered``: spawn, ``POLARS_MAX_THREADS``
= cores / workers, frames handed back as Arrow IPC files in shared memory, at most ``workers + 1`` units
ahead of the writer); the parent writes them in unit order, so the output bytes do not depend on the
number of workers.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.validate import (
    check_file,
    sort_tracks,
    validate_meta,
    validate_tracks,
    values_in_range,
)
from xtrack.pipeline.io import ParquetStreamWriter, check_output, hash_file
from xtrack.pipeline.runner import map_ordered
from xtrack.pipeline.schema import RECORDING_ID, TRACK_ID, RecordingMeta


@dataclass(frozen=True)
class SourceFormat:
    name: str
    module: str
    help: str


#: format name -> adapter (module imported on first use)
FORMATS: dict[str, SourceFormat] = {
    f.name: f
    for f in (
        SourceFormat(
            "highd",
            "xtrack.pipeline.ingest.highd",
            "highD: NN_tracks.csv (+ tracksMeta, recordingMeta), a prefix or a directory",
        ),
        SourceFormat(
            "ngsim",
            "xtrack.pipeline.ingest.ngsim",
            "NGSIM: combined CSV with header (--location) or 18-column trajectories-*.txt",
        ),
        SourceFormat(
            "commonroad",
            "xtrack.pipeline.ingest.commonroad",
            "CommonRoad 2018b XML scenario file(s) or a directory of them",
        ),
        SourceFormat("sumo", "xtrack.pipeline.ingest.sumo", "SUMO FCD output: --fcd-output .xml or .parquet"),
        SourceFormat("mcap", "xtrack.pipeline.ingest.mcap", "mcap log written by xtrack export-mcap"),
        SourceFormat("cslstm-mat", "xtrack.pipeline.ingest.cslstm_mat",
                     "CS-LSTM .mat files (TrainSet/ValSet/TestSet.mat, from preprocess_data.m or export-mat)"),
    )
}


def adapter(fmt: str):
    """The adapter module of ``fmt``; InputError for an unknown or unavailable format."""
    if fmt not in FORMATS:
        raise InputError(None, f"unknown format '{fmt}' (choose one of: {', '.join(FORMATS)})")
    try:
        return importlib.import_module(FORMATS[fmt].module)
    except ModuleNotFoundError as e:
        if e.name == FORMATS[fmt].module:
            raise InputError(None, f"format '{fmt}' is not available in this build") from None
        raise


def discover(sources: Iterable[str | Path], fmt: str) -> list[Path]:
    """All units of all sources, in argument order, each once."""
    mod = adapter(fmt)
    seen: dict[str, Path] = {}
    for s in sources:
        for u in mod.discover(Path(s)):
            seen.setdefault(str(u), Path(u))
    if not seen:
        raise InputError(None, "no input files given")
    return list(seen.values())


# ----------------------------------------------------------------------------------------------------
# Work item, run in this process or in pool workers (``runner.map_ordered``: results and errors in unit
# order, frames handed back through shared-memory spool files).
def _unit(fmt: str, unit: Path, opts: dict) -> tuple[dict[str, str], list[tuple[pl.DataFrame, RecordingMeta, int]]]:
    """Hash, read and validate one unit: ``(hashes, [(frame, meta, n_tracks), ...])``."""
    mod = adapter(fmt)
    files = mod.input_files(unit, **opts) if hasattr(mod, "input_files") else [unit]
    hashes = {str(f): hash_file(check_file(f)) for f in files}
    out = []
    for df, meta in values_in_range(unit, mod.read(unit, **opts)):
        validate_meta(meta, unit)  # the frame rate, whatever the source
        validate_tracks(df, unit)  # in source order (frames that go backwards), then sorted
        df = sort_tracks(df)
        # validated rows are grouped by (recording, track): count the group starts (no hashing)
        new_track = (pl.col(RECORDING_ID) != pl.col(RECORDING_ID).shift(1)) | (
            pl.col(TRACK_ID) != pl.col(TRACK_ID).shift(1)
        )
        n_tracks = df.select(new_track.fill_null(True).sum()).item()
        out.append((df, meta, n_tracks))
    return hashes, out


def ingest(sources: list[Path], fmt: str, out: Path, workers: int = 1, **opts) -> dict:
    """Read every unit of ``sources`` (format ``fmt``) into one Parquet at ``out``.

    Returns stats ``{"rows", "recordings", "tracks", "units"}``. Metadata:
    ``{"stage": "ingest", "format", "config", "recordings": {id: RecordingMeta}, "inputs": {file: hash}}``.
    Nothing is written at ``out`` unless every unit was read and validated.
    """
    opts = {k: v for k, v in opts.items() if v is not None}
    out = Path(out)
    units = discover(sources, fmt)
    mod = adapter(fmt)
    files = [f for u in units for f in (mod.input_files(u, **opts) if hasattr(mod, "input_files") else [u])]
    check_output(out, "ingest", "tracks table", inputs=[*map(Path, sources), *files])
    inputs: dict[str, str] = {}
    metas: dict[str, RecordingMeta] = {}
    origin: dict[str, Path] = {}
    stats = {"rows": 0, "recordings": 0, "tracks": 0, "units": len(units)}
    jobs = [(fmt, u, opts) for u in units]
    with ParquetStreamWriter(out, None) as w:
        for u, (hashes, frames) in zip(units, map_ordered(_unit, jobs, max(1, int(workers)), f"ingest {fmt}",
                                                             owner=out)):
            inputs.update(hashes)
            _add_metas(metas, origin, [m for _, m, _ in frames], u)
            for df, _, n_tracks in frames:
                n = df.num_rows if isinstance(df, pa.Table) else df.height
                if n:
                    w.write(df)
                    stats["rows"] += n
                    stats["tracks"] += n_tracks
        stats["recordings"] = len(metas)
        w.set_meta({
            "stage": "ingest",
            "format": fmt,
            "config": {"format": fmt, **{k: _jsonable(v) for k, v in sorted(opts.items())}},
            "recordings": {k: metas[k].to_json() for k in sorted(metas)},
            "inputs": dict(sorted(inputs.items())),
        })
    return stats


def _add_metas(metas: dict, origin: dict, new: list[RecordingMeta], unit: Path) -> None:
    for m in new:
        if m.recording_id in metas:
            raise InputError(
                unit, f"recording id '{m.recording_id}' was already read from {origin[m.recording_id]}"
            )
        metas[m.recording_id] = m
        origin[m.recording_id] = unit


def _jsonable(v: Any) -> Any:
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v
