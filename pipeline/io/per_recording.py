"""Per-recording readers shared by the stages (every artifact stores its rows grouped by recording, sorted
by (track, frame) within each)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from xtrack.pipeline import schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io.guards import check_memory
from xtrack.pipeline.io.readers import parquet_metadata


def recording_ids(path: Path, meta: dict, what: str) -> list[str]:
    """Sorted recording ids of an artifact, from its ``recordings`` metadata (InputError when absent)."""
    recs = meta.get("recordings")
    if not recs:
        raise InputError(path, f"not a valid {what}: no 'recordings' metadata (was it written by xtrack?)")
    return sorted(recs)


#: bytes of memory a stage needs per row of a recording it reads, on top of the row itself, by default
#: (read, sort, numpy views); derive passes its own, measured figure
WORK_BYTES_PER_ROW = 64


def read_recording(path: str | Path, rec_id: str, columns: list[str] | None = None,
                   bytes_per_row: float | None = None) -> pl.DataFrame:
    """Rows of one recording (predicate pushed down into the Parquet scan: only the row groups whose
    recording_id statistics can match are read), sorted by (track, frame).

    Before anything is read, the memory the recording needs (its rows from the row-group statistics x
    ``bytes_per_row``, default: 3 x the columns' width + :data:`WORK_BYTES_PER_ROW`) is compared with what
    is available (:func:`check_memory`): a recording too large is refused, not a crash."""
    if bytes_per_row is None:
        n_cols = len(columns) if columns is not None else len(pq.read_schema(path).names)
        bytes_per_row = 3 * 8 * n_cols + WORK_BYTES_PER_ROW
    rows = recording_rows(path, rec_id)
    check_memory(path, rows * bytes_per_row, f"recording {rec_id} ({rows} rows)")
    lf = pl.scan_parquet(path).filter(pl.col(schema.RECORDING_ID) == rec_id)
    if columns is not None:
        lf = lf.select(columns)
    try:
        return sort_tracks(lf.collect())
    except FileNotFoundError:
        raise InputError(path, "file not found (deleted while xtrack read it?)") from None


def sort_tracks(df: pl.DataFrame) -> pl.DataFrame:
    """``df`` sorted by (track, frame); returned as is when it already is (every xtrack artifact stores
    its rows in that order within a recording, and a sort of 334k rows costs ~0.1 s per call)."""
    if {schema.TRACK_ID, schema.FRAME} - set(df.columns):
        return df.sort(schema.TRACK_ID, schema.FRAME)
    track = df[schema.TRACK_ID].to_numpy()
    frame = df[schema.FRAME].to_numpy()
    if df[schema.TRACK_ID].null_count() or df[schema.FRAME].null_count():
        return df.sort(schema.TRACK_ID, schema.FRAME)
    d_track, d_frame = np.diff(track), np.diff(frame)
    if np.all((d_track > 0) | ((d_track == 0) & (d_frame > 0))):  # strictly increasing (track, frame): nothing to do
        return df
    return df.sort(schema.TRACK_ID, schema.FRAME)


def recording_rows(path: str | Path, rec_id: str) -> int:
    """Rows of recording ``rec_id`` in an artifact, from its row groups' statistics (no data read): the
    row groups whose recording_id range may hold it (an upper bound when a group spans several)."""
    md = parquet_metadata(path)
    col = md.schema.names.index(schema.RECORDING_ID) if schema.RECORDING_ID in md.schema.names else None
    n = 0
    for i in range(md.num_row_groups):
        rg = md.row_group(i)
        st = rg.column(col).statistics if col is not None else None
        if st is None or not st.has_min_max or st.min <= rec_id <= st.max:
            n += rg.num_rows
    return n
