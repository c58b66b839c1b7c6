"""The predictions artifact: its writer, its readers and its output check, for every stage and script.

``xtrack predict`` builds the table (``pipeline.predict``: ``schema.PREDICTIONS`` columns, then the
``schema.PREDICTIONS_OPTIONAL`` ones the model gives; one row per (window, mode, step), sorted like the
windows, then mode, then step) and writes it with :func:`write_predictions`; ``xtrack crossval`` joins
the folds' files with :func:`merge_predictions`. Metadata of a predict file::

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
from pathlib import Path

import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError

#: the stage whose files these are (``io.check_output``: a predictions path may only hold one of them)
STAGE = "predict"
#: what a predictions file is called in messages
WHAT = "predictions file"


def check_predictions_output(out: str | Path, inputs=()) -> Path:
    """``io.check_output`` for a predictions file at ``out``: absent or an earlier predictions file."""
    return io.check_output(out, STAGE, WHAT, inputs=inputs)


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
