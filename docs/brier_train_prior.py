"""Brier score of a model's maneuver probability against the forecast of its own training class frequencies,
fold by fold of an ``xtrack crossval`` work folder.

    python docs/brier_train_prior.py CROSSVAL_WORKDIR --model x-track-ctx-man

Issue 16's target compares the maneuver probability with "always predicting the training class
frequencies". ``xtrack evaluate`` reports the stricter reference, the evaluated windows' own class
frequencies (the best constant forecast on them), because a predictions file does not know what its model
was trained on. In a cross-validation each test fold has its own training windows, so this script takes,
per fold, the lateral class frequencies of ``fold*/windows.parquet``'s train split as the constant
forecast q and scores it on that fold's test windows: sum_c (q_c - [c is the truth])^2. The model's
probability of class c is the summed ``mode_prob`` of its modes whose ``mode_maneuver`` is c
(``fold*/predictions/MODEL.parquet``). Prints a markdown table: per fold and pooled over all test windows,
the model's Brier, the training-frequency Brier, the test windows' own class-frequency Brier, and the
pooled paired difference model - training frequencies with a 95 % percentile bootstrap interval over
windows (``model.intervals.paired_interval``, 2000 resamples, seed 0).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import polars as pl
import torch

from xtrack.model.constants import MANEUVERS
from xtrack.model.intervals import paired_interval
from xtrack.pipeline import schema
from xtrack.pipeline.predictions import read_predictions
from xtrack.pipeline.report import md_table
from xtrack.pipeline.windows import read_windows_rows

KEYS = list(schema.WINDOW_KEY)


def onehot(labels: pl.Series) -> torch.Tensor:
    """(N, 3) float64 one-hot of the windows' ``maneuver_idx`` (index into MANEUVERS)."""
    return torch.nn.functional.one_hot(torch.tensor(labels.to_numpy(), dtype=torch.int64), len(MANEUVERS)).double()


def model_probs(pred: Path, test: pl.DataFrame) -> torch.Tensor:
    """(N, 3) the model's lateral maneuver probabilities on the rows of ``test`` (same order)."""
    p = (read_predictions([pred])[0].select(*KEYS, schema.MODE, schema.MODE_PROB, schema.MODE_MANEUVER, schema.STEP)
         .filter(pl.col(schema.STEP) == 1)
         .group_by(*KEYS, schema.MODE_MANEUVER).agg(pl.col(schema.MODE_PROB).sum()))
    wide = test.select(KEYS)
    for m in MANEUVERS:
        part = p.filter(pl.col(schema.MODE_MANEUVER) == m).select(*KEYS, pl.col(schema.MODE_PROB).alias(m))
        wide = wide.join(part, on=KEYS, how="left")
    if wide.select(pl.any_horizontal(pl.col(MANEUVERS).is_null())).to_series().all():
        raise SystemExit(f"{pred}: no maneuver probabilities for the fold's test windows")
    return torch.from_numpy(wide.select(MANEUVERS).fill_null(0.0).to_numpy()).double()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--model", required=True, help="model name of the fold predictions files")
    a = ap.parse_args()
    folds = sorted(a.workdir.glob("fold*"), key=lambda f: int(f.name[4:]))
    rows, pooled = [], {"model": [], "train": [], "y": []}
    for fold in folds:
        pred = fold / "predictions" / f"{a.model}.parquet"
        w = read_windows_rows(fold / "windows.parquet", [*KEYS, schema.SPLIT, schema.MANEUVER_IDX])[0]
        train, test = w.filter(pl.col(schema.SPLIT) == "train"), w.filter(pl.col(schema.SPLIT) == "test")
        if not pred.exists() or test.is_empty():
            continue
        q = onehot(train[schema.MANEUVER_IDX]).mean(0, keepdim=True)
        y = onehot(test[schema.MANEUVER_IDX])
        bm = (model_probs(pred, test) - y).square().sum(1)
        bq = (q - y).square().sum(1)
        bf = (y.mean(0, keepdim=True) - y).square().sum(1)
        pooled["model"].append(bm), pooled["train"].append(bq), pooled["y"].append(y)
        freq = " / ".join(f"{v:.3f}" for v in q[0].tolist())
        rows.append([fold.name, str(len(test)), freq, f"{bm.mean():.3f}", f"{bq.mean():.3f}", f"{bf.mean():.3f}"])
    if not rows:
        raise SystemExit(f"{a.workdir}: no fold has predictions of {a.model!r}")
    bm, bq, y = (torch.cat(pooled[k]) for k in ("model", "train", "y"))
    bf = (y.mean(0, keepdim=True) - y).square().sum(1)
    d, lo, hi = paired_interval(bm, bq)
    rows.append(["all", str(len(bm)), "per fold", f"{bm.mean():.3f}", f"{bq.mean():.3f}", f"{bf.mean():.3f}"])
    print(md_table(["fold", "test windows", "train frequencies keep / left / right", f"Brier {a.model}",
                    "Brier (training frequencies)", "Brier (test windows' frequencies)"], rows))
    print(f"\nmodel - training frequencies, all windows: {d:+.3f} [{lo:+.3f}, {hi:+.3f}] (95 % paired bootstrap)")


if __name__ == "__main__":
    main()
