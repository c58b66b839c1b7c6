"""Paired comparison of differently trained runs of one model on the same windows, seeds averaged.

    python docs/compare_runs.py --windows W.parquet --cv CV.parquet \
        --run real=A_seed0.parquet,A_seed1.parquet --run sim2real=C_seed0.parquet,C_seed1.parquet \
        [--run sim=B.parquet] [--reference real] [--recordings REGEX | --not-recordings REGEX]

Per window, each run's ADE / FDE is the mean over its prediction files (training seeds); the table gives
each run's mean, its ratio to CV on the same windows (both with 95 % intervals), and the paired difference to ``--reference``
(another run) with a 95 % percentile bootstrap interval over windows (``model.intervals.paired_interval``,
2000 resamples, seed 0). Mode 0 of multi-modal files is used. ``--recordings`` / ``--not-recordings`` keep
the windows of some recordings only (e.g. ``--not-recordings US101-22_``: US-101's maps other than 22).
Prints a markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import polars as pl
import torch

from xtrack.model.intervals import bootstrap_indices, bootstrap_interval, paired_interval
from xtrack.model.metrics import displacement_errors
from xtrack.pipeline import schema
from xtrack.pipeline.predictions import read_predictions
from xtrack.pipeline.windows import load_windows

KEYS = list(schema.WINDOW_KEY)


def errors(pred: Path, index: pl.DataFrame, fut_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(ADE (N,), FDE (N,)) of a predictions file on the windows of ``index`` (every window must be there)."""
    t_fut = fut_xy.shape[1]
    df = read_predictions([pred])[0].filter(pl.col(schema.MODE) == 0)
    rows = index.select(KEYS).with_row_index("_row")
    j = rows.join(df, on=KEYS, how="inner").sort("_row", schema.STEP)
    if j.height != index.height * t_fut:
        raise SystemExit(f"error: {pred}: covers {j.height // t_fut} of the {index.height} windows")
    xy = torch.from_numpy(j.select(schema.X_LOCAL_M, schema.Y_LOCAL_M).to_numpy().copy()).view(-1, t_fut, 2)
    e = displacement_errors(xy.double(), fut_xy.double())  # (N, T_f) m
    return e.mean(1), e[:, -1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=Path, required=True)
    ap.add_argument("--cv", type=Path, required=True)
    ap.add_argument("--run", action="append", required=True, help="NAME=pred1.parquet[,pred2.parquet...]")
    ap.add_argument("--reference", default=None, help="run NAME the paired differences are taken to")
    ap.add_argument("--split", default="test")
    ap.add_argument("--recordings", default=None, help="only windows whose recording id matches this regex")
    ap.add_argument("--not-recordings", default=None, help="only windows whose recording id does not match it")
    a = ap.parse_args()
    batch, index, _ = load_windows(a.windows, a.split)
    keep = torch.ones(index.height, dtype=torch.bool)
    for pattern, want in ((a.recordings, True), (a.not_recordings, False)):
        if pattern is not None:
            keep &= torch.from_numpy(index[schema.RECORDING_ID].str.contains(pattern).to_numpy() == want)
    if not keep.all():
        index = index.filter(pl.Series(keep.numpy()))
        batch = batch.index(keep.nonzero().squeeze(1))
    cv = errors(a.cv, index, batch.fut_xy)
    runs = {}
    for spec in a.run:
        name, files = spec.split("=", 1)
        per_seed = [errors(Path(f), index, batch.fut_xy) for f in files.split(",")]
        runs[name] = tuple(torch.stack([p[i] for p in per_seed]).mean(0) for i in (0, 1))
    ref = a.reference or next(iter(runs))
    idx = bootstrap_indices(index.height, 0, 2000)  # (2000, N)
    print(f"{index.height} windows; per window the mean over each run's seeds; 95 % bootstrap intervals\n")
    print(f"| run | ADE (m) | ADE / CV | FDE (m) | FDE / CV | ADE - {ref} [95 % CI] | FDE - {ref} [95 % CI] |")
    print("|---|---|---|---|---|---|---|")
    for name, (ade, fde) in {**runs, "cv": cv}.items():
        cells = []
        for v, c in ((ade, cv[0]), (fde, cv[1])):
            lo, hi = bootstrap_interval(v, "mean", seed=0)
            r = v[idx].mean(1) / c[idx].mean(1)  # the ratio to CV, resampled with the same windows
            q = torch.quantile(r, torch.tensor([0.025, 0.975], dtype=r.dtype)).tolist()
            cells += [f"{v.mean():.3f} [{lo:.3f}, {hi:.3f}]", f"{v.mean() / c.mean():.3f} [{q[0]:.3f}, {q[1]:.3f}]"]
        for i, v in enumerate((ade, fde)):
            d, lo, hi = paired_interval(v, runs[ref][i], "mean", seed=0)
            cells.append("-" if name == ref else f"{d:+.3f} [{lo:+.3f}, {hi:+.3f}]")
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
