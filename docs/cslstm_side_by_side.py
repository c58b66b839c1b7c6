"""RMSE at 1..5 s of several runs on the literature's test samples, xtrack's predictions beside the public
CS-LSTM code's per-sample errors, seeds averaged, with paired intervals.

    python docs/cslstm_side_by_side.py --windows lit/windows.parquet --scenarios lit/scenarios.parquet \
        --run public=lit/public/s0.npz,lit/public/s1.npz,lit/public/s2.npz \
        --run cs-lstm=lit/pred/cs-lstm@seed0.parquet,... --run cv=lit/pred/cv.parquet \
        [--reference public] [--json out.json]

A run is one or more files (training seeds): xtrack predictions (``.parquet``, mode 0 = the most likely) or
the ``.npz`` that the public-code evaluation writes (``sq_ft2`` (N, 25) squared errors in ft^2, ``count``
(N, 25) the op_mask, ``ids`` (N, 3) dsId, vehId, frame of TestSet.mat), matched to the windows by the
scenarios' (ds_id, veh_id, t0_frame); the two must agree on which future steps exist. RMSE at t =
sqrt(sum of squared errors at t / samples whose step t exists), CS-LSTM's ``evaluate.py``; a run's RMSE is
the mean of its seeds' RMSE, and "min-max" their range. 95 % intervals: percentile bootstrap (2000
resamples, seed 0) over test samples, and over vehicles (every sample of a resampled vehicle kept: the
frames of one vehicle are far from independent, so this is the honest one); the ratio to ``--reference``
is resampled paired (the same samples for both runs). Prints markdown tables.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.model.constants import FT_M
from xtrack.pipeline import schema
from xtrack.pipeline.predictions import read_predictions
from xtrack.pipeline.windows import load_windows

KEYS = list(schema.WINDOW_KEY)
STEPS = (4, 9, 14, 19, 24)  # 1..5 s at 5 Hz
N_BOOT = 2000


def squared_errors(path: Path, index: pl.DataFrame, gt: np.ndarray, mask: np.ndarray, ids: dict) -> np.ndarray:
    """(N, T_f) squared Euclidean errors (m^2) of one file, 0 where the step does not exist."""
    n, t_fut = mask.shape
    if path.suffix == ".npz":
        d = np.load(path)
        try:
            rows = np.array([ids[tuple(int(x) for x in r)] for r in d["ids"]])
        except KeyError as e:
            raise SystemExit(f"error: {path}: sample {e} is not among the windows' test samples") from None
        if len(rows) != n:
            raise SystemExit(f"error: {path}: {len(rows)} samples, the windows' test split has {n}")
        sq, cnt = np.zeros((n, t_fut)), np.zeros((n, t_fut), bool)
        sq[rows], cnt[rows] = d["sq_ft2"] * FT_M**2, d["count"].astype(bool)
        if not (cnt == mask).all():
            raise SystemExit(f"error: {path}: its future steps differ from the windows' fut_mask")
        return sq
    df = read_predictions([path])[0].filter(pl.col(schema.MODE) == 0)
    j = index.select(KEYS).with_row_index("_row").join(df, on=KEYS, how="inner").sort("_row", schema.STEP)
    if j.height != n * t_fut:
        raise SystemExit(f"error: {path}: covers {j.height // t_fut} of the {n} test windows")
    xy = j.select(schema.X_LOCAL_M, schema.Y_LOCAL_M).to_numpy().reshape(n, t_fut, 2)
    return ((xy - gt) ** 2).sum(-1) * mask


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=Path, required=True)
    ap.add_argument("--scenarios", type=Path, required=True, help="the cslstm scenarios (ds_id, veh_id)")
    ap.add_argument("--run", action="append", required=True, help="NAME=FILE[,FILE...]")
    ap.add_argument("--reference", help="run the ratios are to (default: the first)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    batch, index, _ = load_windows(a.windows, "test")
    mask = batch.fut_mask.numpy()
    gt = batch.fut_xy.double().numpy()
    scen = pl.read_parquet(a.scenarios).select(*KEYS, schema.DS_ID, schema.VEH_ID, schema.SPLIT_GROUP)
    index = index.select(KEYS).with_row_index("_row").join(scen, on=KEYS, how="left").sort("_row")
    ids = {r: i for i, r in enumerate(index.select(schema.DS_ID, schema.VEH_ID, schema.T0_FRAME).iter_rows())}
    runs = {}
    for spec in a.run:
        name, _, files = spec.partition("=")
        runs[name] = [squared_errors(Path(f), index, gt, mask, ids) for f in files.split(",")]
    ref = a.reference or next(iter(runs))
    n = len(index)
    cnt = mask[:, STEPS].astype(float)
    veh = index.select(pl.concat_str(schema.SPLIT_GROUP, pl.col(schema.VEH_ID).cast(str), separator="/"))
    _, vinv = np.unique(veh.to_series().to_numpy(), return_inverse=True)
    n_veh = int(vinv.max()) + 1
    rng = np.random.default_rng(0)
    weights = {"samples": [np.bincount(rng.integers(0, n, n), minlength=n) for _ in range(N_BOOT)],
               "vehicles": [np.bincount(rng.integers(0, n_veh, n_veh), minlength=n_veh)[vinv] for _ in range(N_BOOT)]}

    def rmse(name: str, w: np.ndarray) -> np.ndarray:  # (5,) the seeds' mean
        den = (cnt * w[:, None]).sum(0)
        return np.mean([np.sqrt((sq[:, STEPS] * w[:, None]).sum(0) / den) for sq in runs[name]], 0)

    one = np.ones(n)
    res = {"samples": n, "vehicles": n_veh, "per_horizon": cnt.sum(0).astype(int).tolist(), "reference": ref,
           "runs": {}}
    for name in runs:
        per_seed = [np.sqrt(sq[:, STEPS].sum(0) / cnt.sum(0)) for sq in runs[name]]
        r = {"seeds": len(runs[name]), "rmse": rmse(name, one).tolist(),
             "min": np.min(per_seed, 0).tolist(), "max": np.max(per_seed, 0).tolist()}
        for kind, ws in weights.items():
            b = np.stack([rmse(name, w) for w in ws])
            r[f"ci_{kind}"] = np.percentile(b, [2.5, 97.5], 0).T.tolist()
            if name != ref:
                q = np.stack([rmse(name, w) / rmse(ref, w) for w in ws])
                r[f"ratio_ci_{kind}"] = np.percentile(q, [2.5, 97.5], 0).T.tolist()
        r["ratio"] = (rmse(name, one) / rmse(ref, one)).tolist()
        res["runs"][name] = r
    print(f"{n} test samples of {n_veh} vehicles; samples whose step exists at 1..5 s: "
          f"{' / '.join(str(c) for c in res['per_horizon'])}\n")
    print("| run | seeds | RMSE 1 / 2 / 3 / 4 / 5 s (m) | 5 s: seeds' range | 5 s [95 % CI samples] [vehicles] |")
    print("|---|---|---|---|---|")
    for name, r in res["runs"].items():
        lo, hi = r["ci_samples"][-1], r["ci_vehicles"][-1]
        print(f"| {name} | {r['seeds']} | {' / '.join(f'{x:.2f}' for x in r['rmse'])} | "
              f"{r['min'][-1]:.2f}-{r['max'][-1]:.2f} | {r['rmse'][-1]:.2f} [{lo[0]:.2f}, {lo[1]:.2f}] "
              f"[{hi[0]:.2f}, {hi[1]:.2f}] |")
    print(f"\n| run | RMSE / {ref}'s, 1 / 2 / 3 / 4 / 5 s | 5 s [95 % CI samples] [vehicles] |")
    print("|---|---|---|")
    for name, r in res["runs"].items():
        if name == ref:
            continue
        lo, hi = r["ratio_ci_samples"][-1], r["ratio_ci_vehicles"][-1]
        print(f"| {name} | {' / '.join(f'{x:.3f}' for x in r['ratio'])} | {r['ratio'][-1]:.3f} "
              f"[{lo[0]:.3f}, {lo[1]:.3f}] [{hi[0]:.3f}, {hi[1]:.3f}] |")
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
