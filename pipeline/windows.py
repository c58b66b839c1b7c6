"""Reader of windows.parquet (written by ``pipeline.window``): the whole file into one WindowBatch.

Array columns are stored flat as ``pl.Array(dtype, prod(shape))``; ``Series.to_numpy()`` on such a column
gives one contiguous (B, prod(shape)) array, reshaped with the shapes from the metadata, so loading needs
no Python loop over rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import torch

from xtrack.model.batch import WindowBatch
from xtrack.model.contract import BATCH
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError


def _array(df: pl.DataFrame, col: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    a = df[col].to_numpy() if df.height else np.zeros((0, int(np.prod(shape))), dtype=dtype)
    return np.ascontiguousarray(a.reshape((df.height, *shape)).astype(dtype, copy=False))


def load_windows(path: str | Path, split: str | None = None) -> tuple[WindowBatch, pl.DataFrame, dict]:
    """Load windows.parquet (optionally one split: 'train' | 'val' | 'test').

    Returns
    -------
    batch: WindowBatch (B rows; shapes in ``model.batch``), validated, ``dt_s`` from the metadata;
        ``fut_mask`` None when every future step of the loaded windows exists (always for the paper's
        balanced windows, and for files written before the mask existed), so losses and metrics take
        their unmasked path.
    index: pl.DataFrame, one row per window in the same order: ``schema.WINDOW_SCALARS`` columns plus
        ``origin_x_m``, ``origin_y_m`` (source frame, m), ``fut_frames`` (Array of T_f source frames) and
        ``slot_track_id`` (Array of S track ids, -1 = none or ghost; the batch holds no ids) and
        ``grid_track_id`` (Array of G = 39 social-grid cells' track ids, -1 = empty).
    meta: the file's metadata (``t_hist``, ``t_fut``, ``dt_s``, ``rate_hz``, ``ghost_mode``, ``recordings``,
        ``array_shapes``, ...).
    """
    path = Path(path)
    meta = io.read_meta(path)
    if meta.get("stage") != "window" or "array_shapes" not in meta:
        raise InputError(path, "not a windows artifact (no window-stage metadata; run `xtrack window`)")
    missing = sorted(set(schema.WINDOW_ARRAYS) - schema.WINDOW_ARRAYS_OPTIONAL - set(meta["array_shapes"]))
    if missing:
        raise InputError(path, f"written by an older xtrack (no {', '.join(missing)}); re-run `xtrack window`")
    if split is not None and split not in schema.SPLITS:
        raise InputError(path, f"unknown split {split!r}; expected one of {', '.join(schema.SPLITS)}")
    present = [a for a in schema.WINDOW_ARRAYS if a in meta["array_shapes"]]
    need = schema.names(schema.WINDOW_SCALARS) + present
    df, _ = io.read_parquet(path, required=need, what="windows artifact")
    if split is not None:
        df = df.filter(pl.col(schema.SPLIT) == split)
    shapes = {k: tuple(v) for k, v in meta["array_shapes"].items()}
    arrays = {}
    for name, (dtype, _) in schema.WINDOW_ARRAYS.items():
        if name not in present:
            continue
        try:
            arrays[name] = _array(df, name, dtype, shapes[name])
        except (KeyError, ValueError) as e:
            raise InputError(path, f"column {name} does not match its metadata shape ({e})") from None
        if dtype.startswith("float") and not np.isfinite(arrays[name]).all():  # the window stage writes none
            raise InputError(path, f"column {name} holds NaN / infinite values: refusing it")
    # Arrow-backed numpy views are read-only; torch needs writable memory, so take ownership once here.
    # A model input's column has its WindowBatch field's name (maneuver_idx feeds ``maneuver``); fut_mask below.
    tensors = {a.field: torch.from_numpy(np.require(arrays[a.name] if a.shape else df[a.name].to_numpy(),
                                                    a.dtype, "W")) for a in BATCH if not a.optional}
    fut_mask = arrays.get(schema.FUT_MASK)
    if fut_mask is not None and not fut_mask.all():
        tensors["fut_mask"] = torch.from_numpy(np.require(fut_mask, requirements="W"))
    batch = WindowBatch(**tensors, dt_s=float(meta["dt_s"]))
    try:
        batch.validate()
    except ValueError as e:
        raise InputError(path, f"invalid windows: {e}") from None
    origin = arrays[schema.ORIGIN_XY]
    index = df.select(schema.names(schema.WINDOW_SCALARS)).with_columns(
        pl.Series(schema.ORIGIN_X_M, origin[:, 0]), pl.Series(schema.ORIGIN_Y_M, origin[:, 1]), df[schema.FUT_FRAMES],
        df[schema.SLOT_TRACK_ID], df[schema.GRID_TRACK_ID])
    return batch, index, meta


def read_windows_meta(path: str | Path) -> dict:
    """The metadata of a windows file (``pipeline.window``'s docstring; {} if it has none), without its rows."""
    return io.read_meta(path)


def read_windows_rows(path: str | Path, columns: list[str] | None = None) -> tuple[pl.DataFrame, dict]:
    """The rows of a windows file as stored (array columns flat, unvalidated: for copying them, e.g. the
    merge of fold windows, or reading a few scalar ``columns``, each required) and its metadata."""
    return io.read_parquet(path, columns=columns, required=columns, what="windows artifact")
