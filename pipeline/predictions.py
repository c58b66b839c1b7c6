"""The predictions artifact: its writer, its readers and its output check, for every stage and script.

``xtrack predict`` (``pipeline.predict``) builds the table with :func:`predictions_frame`
(``schema.PREDICTIONS`` columns, then the ``schema.PREDICTIONS_OPTIONAL`` ones the model gives; one row per
(window, mode, step), sorted like the windows, then mode, then step) and writes it with
:func:`write_predictions`; ``xtrack crossval`` joins the folds' files with :func:`merge_predictions`. Metadata of a predict file::

    {"stage": "predict", "model", "windows": hash of windows.parquet, "split", "source": provenance
     (a trained run's "run", "checkpoint" hash, "epoch" and, where the wall-clock cap ended its training,
     "time_cap"; or "baseline"), "t_fut", "dt_s", "recordings"}

and of a merged one ``{"stage": "predict", "crossval": [the fold files, relative to the merged one]}``.

Readers: :func:`read_scored` (evaluate: required columns, at least one row, finite values),
:func:`read_predictions` (viz and export-mcap: every file's schema columns in one frame),
:func:`read_predictions_meta` and :func:`time_caps` (the metadata). Every reader names the file in its
errors (``InputError``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.frames import local_to_source

#: the stage whose files these are (``io.check_output``: a predictions path may only hold one of them)
STAGE = "predict"
#: what a predictions file is called in messages
WHAT = "predictions file"


def check_predictions_output(out: str | Path, inputs=()) -> Path:
    """``io.check_output`` for a predictions file at ``out``: absent or an earlier predictions file."""
    return io.check_output(out, STAGE, WHAT, inputs=inputs)


def fut_frames_matrix(index: pl.DataFrame, t_fut: int) -> np.ndarray:
    """(N, T_f) int64 future source frames from the index's fut_frames (list or array column)."""
    s = index[schema.FUT_FRAMES]
    flat = s.explode() if s.dtype == pl.List else s.arr.explode()
    return flat.to_numpy().astype(np.int64).reshape(index.height, t_fut)


def origins(index: pl.DataFrame) -> np.ndarray:
    """(N, 2) float64 source coordinates of each window's local origin."""
    return np.stack([index[schema.ORIGIN_X_M].to_numpy(), index[schema.ORIGIN_Y_M].to_numpy()], axis=-1).astype(np.float64)


@dataclass
class ModeColumns:
    """What a multi-modal model adds to the predictions of N windows with K modes: prob (N, K) (most likely
    first), scale (N, K, T_f, 2) Laplace scale of local x / y in m or None, lateral (N, K) int64 index into
    MANEUVERS and braking (N, K) bool of maneuver-conditioned modes, or None."""

    prob: np.ndarray
    scale: np.ndarray | None = None
    lateral: np.ndarray | None = None
    braking: np.ndarray | None = None


def predictions_frame(
    index: pl.DataFrame, xy_local: np.ndarray, controls: np.ndarray | None, dt_s: float, name: str,
    states: np.ndarray | None = None, modes: ModeColumns | None = None,
) -> pl.DataFrame:
    """Long predictions table, one row per (window, mode, step), from local predictions xy_local (N, T_f, 2)
    or (N, K, T_f, 2) m, controls (a_lon m/s^2, yaw rate rad/s) and rollout states (speed m/s, local heading
    rad) of the same shape or None, and, for K > 1 modes, their ``modes`` columns (modes sorted most likely
    first). Without ``modes`` every window has one mode, 0, of probability 1."""
    if xy_local.ndim == 3:  # single-mode: K = 1
        xy_local, controls, states = (None if a is None else a[:, None] for a in (xy_local, controls, states))
    n, k, t_fut = xy_local.shape[:3]
    prob = np.ones((n, 1)) if modes is None else modes.prob
    if prob.shape != (n, k):
        raise ValueError(f"mode probabilities {prob.shape}, expected {(n, k)}")
    per = k * t_fut  # rows per window
    src = local_to_source(
        xy_local.astype(np.float64),
        origins(index)[:, None, None, :],
        index[schema.ROT_RAD].to_numpy()[:, None, None],
        index[schema.Y_SIGN].to_numpy()[:, None, None],
    )  # (N, K, T_f, 2)
    steps = np.arange(1, t_fut + 1, dtype=np.int64)
    cols = {
        schema.RECORDING_ID: np.repeat(index[schema.RECORDING_ID].to_numpy(), per),
        schema.TRACK_ID: np.repeat(index[schema.TRACK_ID].to_numpy(), per),
        schema.T0_FRAME: np.repeat(index[schema.T0_FRAME].to_numpy(), per),
        schema.MODE: np.tile(np.repeat(np.arange(k, dtype=np.int64), t_fut), n),
        schema.MODE_PROB: np.repeat(prob.astype(np.float64).reshape(-1), t_fut),
        schema.STEP: np.tile(steps, n * k),
        schema.FRAME: np.repeat(fut_frames_matrix(index, t_fut)[:, None], k, 1).reshape(-1),
        schema.T_S: np.tile(steps * dt_s, n * k),
        schema.X_M: src[..., 0].reshape(-1),
        schema.Y_M: src[..., 1].reshape(-1),
        schema.X_LOCAL_M: xy_local[..., 0].reshape(-1).astype(np.float64),
        schema.Y_LOCAL_M: xy_local[..., 1].reshape(-1).astype(np.float64),
        schema.MODEL: np.full(n * per, name, dtype=object),
    }
    df = schema.conform(pl.DataFrame(cols), schema.PREDICTIONS)
    extra = {}
    scale = None if modes is None else modes.scale
    for arr, names in ((controls, (schema.A_LON_MPS2, schema.YAW_RATE_RPS)),
                       (states, (schema.SPEED_MPS, schema.HEADING_LOCAL_RAD)),
                       (scale, (schema.SCALE_X_LOCAL_M, schema.SCALE_Y_LOCAL_M))):
        if arr is not None:
            extra |= {c: arr[..., i].reshape(-1).astype(np.float64) for i, c in enumerate(names)}
    if modes is not None and modes.lateral is not None:
        extra[schema.MODE_MANEUVER] = np.repeat(np.asarray(schema.MANEUVERS, dtype=object)[modes.lateral].reshape(-1),
                                                t_fut)
    if modes is not None and modes.braking is not None:
        extra[schema.MODE_BRAKING] = np.repeat(modes.braking.astype(bool).reshape(-1), t_fut)
    if extra:
        opt = tuple(c for c in schema.PREDICTIONS_OPTIONAL if c.name in extra)
        df = pl.concat([df, schema.conform(pl.DataFrame(extra), opt)], how="horizontal")
    return df


def write_predictions(df: pl.DataFrame, out: str | Path, meta: dict) -> Path:
    """Write the predictions table ``df`` with its metadata ``meta`` (module docstring) atomically."""
    return io.write_parquet(df, out, meta)


def merge_predictions(paths: list[Path], out: Path) -> None:
    """Concatenate the fold predictions files ``paths`` into ``out``, sorted by window, mode and step (a
    column only some folds have is null in the others)."""
    check_predictions_output(out, inputs=paths)
    df = pl.concat([pl.read_parquet(p) for p in paths], how="diagonal_relaxed")
    write_predictions(df.sort(*schema.WINDOW_KEY, schema.MODE, schema.STEP), out,
                      {"stage": STAGE, "crossval": [os.path.relpath(p, out.parent) for p in paths]})  # workdir-relative


def read_predictions_meta(path: str | Path) -> dict:
    """The metadata of a predictions file (module docstring; {} if it has none)."""
    return io.read_meta(path)


def read_scored(path: Path, required: list[str], optional: list[str]) -> pl.DataFrame:
    """The ``required`` and ``optional`` columns of one predictions file, conformed to the schema (an
    optional column the file lacks is null). InputError when a required column is missing, the file has
    no rows, or one of the columns holds NaN / inf."""
    cols = tuple(c for c in schema.PREDICTIONS if c.name in required)
    opt = tuple(c for c in schema.PREDICTIONS_OPTIONAL if c.name in optional)
    df, _ = io.read_parquet(path, required=required, what=WHAT)
    have = set(df.columns)
    if df.height == 0:
        raise InputError(path, "predictions file has no rows")
    io.refuse_non_finite(df, path, [c.name for c in cols + opt], ident=(*schema.WINDOW_KEY, schema.MODEL, schema.STEP))
    return schema.conform(df.with_columns([pl.lit(None, dtype=c.dtype).alias(c.name) for c in opt
                                           if c.name not in have]), cols + opt)


def read_predictions(paths: list[Path], what: str = WHAT,
                     one_file_per_model: bool = True) -> tuple[pl.DataFrame, dict[str, Path]]:
    """Every file's ``schema.PREDICTIONS`` columns and the optional ones it has, in one frame (an
    optional column only some files have is null in the others), and model -> the file it came from.
    ``one_file_per_model``: InputError when a model appears in two files. No files: an empty frame."""
    frames = []
    seen: dict[str, Path] = {}
    for p in paths:
        df, _ = io.read_parquet(p, required=schema.names(schema.PREDICTIONS), what=what)
        for m in df[schema.MODEL].unique().to_list():
            if m in seen and one_file_per_model:
                raise InputError(p, f"model {m!r} also appears in {seen[m]}")
            seen[m] = p
        keep = schema.names(schema.PREDICTIONS) + [
            c.name for c in schema.PREDICTIONS_OPTIONAL if c.name in df.columns
        ]
        frames.append(df.select(keep))
    if not frames:
        return pl.DataFrame(schema=schema.polars_schema(schema.PREDICTIONS)), seen
    return pl.concat(frames, how="diagonal_relaxed"), seen


def time_caps(paths: list[Path]) -> dict[str, dict]:
    """{model: the ``time_cap`` record its run left} for the models whose training the wall-clock cap ended
    (``pipeline.train``; carried in the predictions' metadata by ``predict``)."""
    out = {}
    for p in paths:
        meta = read_predictions_meta(p)
        src = meta.get("source")
        cap = src.get("time_cap") if isinstance(src, dict) else None
        if cap and meta.get("model"):
            out[str(meta["model"])] = cap
    return out
