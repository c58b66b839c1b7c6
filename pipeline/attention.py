"""The attention artifact: a model's attention over the 9 slots, the sidecar of a predictions file.

``xtrack predict --out pred_X.parquet`` writes, for models that return attention (``ModelOutput.attention``:
X-TRACK / X-TRAJ 2 GAT layers x 4 heads, Two-Channel 2 x 3, MHA-LSTM 1 x 4), ``pred_X.attention.parquet``
beside it (:func:`sidecar_path`): ``schema.ATTENTION`` columns, one row per (window, layer, head, slot),
sorted like the windows, then layer (1-based), head, slot. Metadata::

    {"stage": "predict-attention", "model": name, "windows": hash of windows.parquet,
     "predictions": hash of the predictions file written with it, "layers": L, "heads": H, "slots": S}

``predictions`` ties the sidecar to the exact predictions file it was written with, so a reader can tell a
stale sidecar from a current one. One writer (:func:`write_attention`), one reader (:func:`read_attention`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError

STAGE = "predict-attention"
SUFFIX = ".attention.parquet"


def sidecar_path(predictions: str | Path) -> Path:
    """``pred.parquet`` -> ``pred.attention.parquet`` (a name without ``.parquet`` just gets the suffix)."""
    p = Path(predictions)
    return p.with_name(p.name.removesuffix(".parquet") + SUFFIX)


def attention_frame(index: pl.DataFrame, attention: list[np.ndarray], slot_valid: np.ndarray,
                    model: str) -> pl.DataFrame:
    """Long attention table of N windows.

    index: the windows' index frame (``load_windows``; needs recording_id, track_id, t0_frame,
    slot_track_id), N rows. attention: per layer an (N, S, H) array; slot_valid (N, S) bool. Weights of
    invalid slots are written as 0 (the models give them exactly 0 already). Rows: window-major, then layer,
    head, slot, so N * L * H * S rows.
    """
    a = np.stack([np.asarray(x, dtype=np.float64) for x in attention])  # (L, N, S, H)
    L, N, S, H = a.shape
    if N != index.height or slot_valid.shape != (N, S):
        raise ValueError(f"attention {a.shape[1:]} does not match {index.height} windows / slots {slot_valid.shape}")
    w = np.where(np.asarray(slot_valid, dtype=bool)[None, :, :, None], a, 0.0)
    w = w.transpose(1, 0, 3, 2)  # (N, L, H, S)
    per = L * H * S
    slot_ids = np.asarray(index[schema.SLOT_TRACK_ID].to_list(), dtype=np.int64).reshape(N, S)
    cols = {
        schema.RECORDING_ID: np.repeat(index[schema.RECORDING_ID].to_numpy(), per),
        schema.TRACK_ID: np.repeat(index[schema.TRACK_ID].to_numpy(), per),
        schema.T0_FRAME: np.repeat(index[schema.T0_FRAME].to_numpy(), per),
        schema.MODEL: np.full(N * per, model, dtype=object),
        schema.LAYER: np.tile(np.repeat(np.arange(1, L + 1), H * S), N),
        schema.HEAD: np.tile(np.repeat(np.arange(H), S), N * L),
        schema.SLOT: np.tile(np.arange(S), N * L * H),
        schema.SLOT_TRACK_ID: np.broadcast_to(slot_ids[:, None, None, :], (N, L, H, S)).reshape(-1),
        schema.WEIGHT: w.reshape(-1),
    }
    return schema.conform(pl.DataFrame(cols), schema.ATTENTION)


def write_attention(df: pl.DataFrame, out: str | Path, model: str, windows_hash: str, predictions_hash: str,
                    layers: int, heads: int) -> Path:
    """Write an :func:`attention_frame` table atomically with its metadata (deterministic bytes)."""
    meta = {"stage": STAGE, "model": model, "windows": windows_hash, "predictions": predictions_hash,
            "layers": int(layers), "heads": int(heads), "slots": schema.N_SLOTS}
    return io.write_parquet(schema.conform(df, schema.ATTENTION), out, meta)


def read_attention(path: str | Path) -> tuple[pl.DataFrame, dict]:
    """(table with ``schema.ATTENTION`` columns, metadata) of an attention artifact; InputError otherwise."""
    path = Path(path)
    meta = io.read_meta(path)
    if meta.get("stage") != STAGE:
        raise InputError(path, "not an attention artifact (no predict-attention metadata; written by `xtrack predict`)")
    df, _ = io.read_parquet(path, required=schema.names(schema.ATTENTION), what="attention artifact")
    return schema.conform(df, schema.ATTENTION), meta
