"""Rows of the predictions and attention artifacts aligned with the windows a ``Scene`` shows
(``viz.scene``): one array per quantity over (model, window, ...), NaN where an artifact has no row."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import schema
from xtrack.pipeline.errors import InputError

KEYS = list(schema.WINDOW_KEY)


def check_known(index: pl.DataFrame, rows: pl.DataFrame, paths: list[Path], what: str) -> None:
    """InputError naming ``paths`` when a window of ``rows`` (an artifact's rows, ``what`` in the message) is
    not in ``index`` (the windows file's)."""
    unknown = rows.select(KEYS).unique().join(index.select(KEYS), on=KEYS, how="anti")
    if unknown.height:
        r = unknown.sort(KEYS).row(0)
        where = paths[0] if len(paths) == 1 else ", ".join(map(str, paths))
        raise InputError(
            where,
            f"{unknown.height} {what} window(s) are not in the windows file "
            f"(first: recording {r[0]}, track {r[1]}, t0 frame {r[2]})",
        )


def _joined(index: pl.DataFrame, preds: pl.DataFrame, models: list[str], t_fut: int) -> pl.DataFrame:
    """Prediction rows of the windows in ``index`` with their window row ``_w`` and model number ``_m``."""
    return (
        preds.join(index.select(KEYS).with_row_index("_w"), on=KEYS, how="inner")
        .with_columns(pl.col(schema.MODEL).replace_strict(models, list(range(len(models))),
                                                          return_dtype=pl.Int64).alias("_m"))
        .filter(pl.col(schema.STEP).is_between(1, t_fut) & (pl.col(schema.MODE) >= 0))
    )


def scatter_predictions(index: pl.DataFrame, preds: pl.DataFrame,
                        t_fut: int) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Predictions -> (models, xy, controls, states) of the most likely mode (mode 0), each (M, B, T_f, 2),
    aligned with ``index`` rows (NaN where a model has no value)."""
    models = sorted(preds[schema.MODEL].unique().to_list())
    B = index.height
    arrays = [np.full((len(models), B, t_fut, 2), np.nan) for _ in range(3)]
    if not models or B == 0:
        return models, *arrays
    j = _joined(index, preds, models, t_fut).filter(pl.col(schema.MODE) == 0)
    m, w, k = j["_m"].to_numpy(), j["_w"].to_numpy().astype(np.int64), j[schema.STEP].to_numpy() - 1
    pairs = ((schema.X_LOCAL_M, schema.Y_LOCAL_M), (schema.A_LON_MPS2, schema.YAW_RATE_RPS),
             (schema.SPEED_MPS, schema.HEADING_LOCAL_RAD))
    for arr, cols in zip(arrays, pairs):
        for c, col in enumerate(cols):
            if col in j.columns:
                arr[m, w, k, c] = j[col].cast(pl.Float64).fill_null(np.nan).to_numpy()
    return models, *arrays


def scatter_modes(index: pl.DataFrame, preds: pl.DataFrame, models: list[str],
                  t_fut: int) -> tuple[np.ndarray, np.ndarray]:
    """Every mode: (xy (M, B, K, T_f, 2) local m, prob (M, B, K)) aligned with ``index`` rows and ``models``,
    K the most modes of any model (NaN where a model has no such mode)."""
    K = int(preds[schema.MODE].max()) + 1 if preds.height else 1
    xy = np.full((len(models), index.height, K, t_fut, 2), np.nan)
    prob = np.full((len(models), index.height, K), np.nan)
    if not models or index.height == 0:
        return xy, prob
    j = _joined(index, preds, models, t_fut)
    m, w = j["_m"].to_numpy(), j["_w"].to_numpy().astype(np.int64)
    k, t = j[schema.MODE].to_numpy(), j[schema.STEP].to_numpy() - 1
    xy[m, w, k, t, 0] = j[schema.X_LOCAL_M].to_numpy()
    xy[m, w, k, t, 1] = j[schema.Y_LOCAL_M].to_numpy()
    prob[m, w, k] = j[schema.MODE_PROB].to_numpy()
    return xy, prob


def scatter_attention(index: pl.DataFrame, df: pl.DataFrame, meta: dict) -> dict[str, np.ndarray]:
    """One attention artifact -> model -> (L, B, S, H) weights aligned with ``index`` rows (NaN: no row)."""
    L, H, S = int(meta["layers"]), int(meta["heads"]), int(meta.get("slots", schema.N_SLOTS))
    out = {}
    for model in sorted(df[schema.MODEL].unique().to_list()):
        w = np.full((L, index.height, S, H), np.nan)
        j = df.filter(pl.col(schema.MODEL) == model).join(index.select(KEYS).with_row_index("_w"), on=KEYS)
        w[j[schema.LAYER].to_numpy() - 1, j["_w"].to_numpy().astype(np.int64), j[schema.SLOT].to_numpy(),
          j[schema.HEAD].to_numpy()] = j[schema.WEIGHT].to_numpy()
        out[model] = w
    return out
