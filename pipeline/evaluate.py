"""The ``evaluate`` stage: predictions joined with the windows' ground truth -> the paper's metrics.

Joins every prediction row to its window on (recording_id, track_id, t0_frame) and its ground-truth step
(``fut_xy[step - 1]``, local frame). The point-forecast metrics score mode 0 (the most likely); the
multi-modal ones (table M) every mode of a window with its probability. Each model is evaluated on the windows it predicted; when models
cover different window sets a warning is printed (the paper's tables need the same set).

Report directory (written atomically)::

    metrics.json          {"windows", "dt_s", "horizons_s", "same_window_set", "bootstrap", "models": [row per
                          model: its ``model_metrics`` entry + "intervals" and "vs_cv"]}
    metrics.md            one table per ``model.metric_registry.TABLES`` entry (A: RMSE at 1..5 s, B: ADE / FDE
                          overall and per maneuver, C: feasibility within / at the junction) and table D:
                          95 % bootstrap intervals and paired differences to CV
    rmse_vs_horizon.png   RMSE against horizon, one line per model (its palette colour, ``pipeline.palette``)
    reliability.png       reliability diagrams of the maneuver and mode probabilities (only when some model
                          gives them; the bins are in metrics.json under each model's "reliability")

Protocols (``protocol``, default the windows' own): ``paper`` gives the tables above. ``cslstm`` (windows of
``balance --protocol cslstm``: every sample, short futures masked) puts table L first, the literature's
table as CS-LSTM's ``evaluate.py`` computes it: per horizon h = 1..5 s the RMSE over every sample whose
step at h exists (sqrt of the masked sum of squared Euclidean errors over their count; in metres where the
reference multiplies its feet by 0.3048), the number of those samples, and where a model gives scales the
mixture NLL of the position at h; CV's row first, the sanity line to set beside a published table. Every
other table is then computed on the same windows with the missing steps left out (``model.metrics``).

This module computes the report (``compute``, ``evaluate``); ``pipeline.report`` renders its Markdown, writes
the report directory and reads ``metrics.json`` back; ``pipeline.plots`` draws its figures.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import polars as pl
import torch

from xtrack.model.intervals import BOOTSTRAP_SAMPLES, aggregate, bootstrap_interval, defined, paired_interval
from xtrack.model.metric_registry import METRICS, EvalInputs, per_window_values, reliabilities
from xtrack.model.metrics import HORIZONS_S, horizon_step
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.plots import fitted_top, plot_rmse  # noqa: F401 (re-exported for docs/figures.py)
from xtrack.pipeline.predictions import read_scored, time_caps
from xtrack.pipeline.report import BASELINE_REFERENCE, check_report_output, get_path, write_report

KEYS = list(schema.WINDOW_KEY)
_ROW = "__window_row"  # row of the window in load_windows order (internal join column)
_FILE = "__file"
PRED_REQUIRED = [*KEYS, schema.MODE, schema.MODE_PROB, schema.STEP, schema.X_LOCAL_M, schema.Y_LOCAL_M, schema.MODEL]
#: optional prediction columns evaluate reads where a file has them (multi-modal models)
PRED_MODE_OPTIONAL = [schema.SCALE_X_LOCAL_M, schema.SCALE_Y_LOCAL_M, schema.MODE_MANEUVER]
#: tolerance of "the mode probabilities of a window sum to 1"
PROB_SUM_TOL = 1e-6
#: below this many scored windows evaluate warns that its figures are mostly noise
FEW_WINDOWS = 100
#: seed of the bootstrap resampling (fixed: the same predictions give the same intervals)
BOOTSTRAP_SEED = 0


def _read_predictions(paths: list[Path]) -> pl.DataFrame:
    """Every file's required columns (and the optional mode columns, null where a file lacks them)."""
    frames = [read_scored(p, PRED_REQUIRED, PRED_MODE_OPTIONAL).with_columns(pl.lit(i, dtype=pl.Int64).alias(_FILE))
              for i, p in enumerate(paths)]
    return pl.concat(frames)


def _round(obj):
    """Round floats to 1e-6 (NaN / inf -> None) recursively, so metrics.json is byte-stable."""
    if isinstance(obj, float):
        return round(obj, 6) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round(v) for v in obj]
    return obj


def _set(d: dict, key: tuple[str, ...], value) -> None:
    for k in key[:-1]:
        d = d.setdefault(k, {})
    d[key[-1]] = value


def model_metrics(pred_xy: torch.Tensor, true_xy: torch.Tensor, init_state: torch.Tensor,
                  maneuver: np.ndarray, dt_s: float, attention: torch.Tensor | None = None,
                  modes_xy: torch.Tensor | None = None, mode_prob: torch.Tensor | None = None,
                  modes_scale: torch.Tensor | None = None, maneuver_prob: torch.Tensor | None = None,
                  fut_mask: torch.Tensor | None = None,
                  ) -> tuple[dict, dict[str, torch.Tensor]]:
    """Metrics of one model: pred_xy / true_xy (N, T_f, 2) local m (pred_xy: the most likely mode),
    init_state (N, 4), maneuver (N,) idx, attention (N, L, S, H) or None; a multi-modal model's modes_xy
    (N, K, T_f, 2), mode_prob (N, K), modes_scale (N, K, T_f, 2) and maneuver_prob (N, C) where it gives them;
    fut_mask (N, T_f) the true step exists (None: every step does; else windows where a metric is undefined
    are left out of its aggregate).

    Returns (the model's metrics.json entry: {"n_windows", one key path per ``model.metric_registry.METRICS``
    entry (e.g. "ade", "rmse": {"1s".."5s"}, "feasibility": {...}), "per_maneuver": {name: {"n", ...}},
    "reliability" (where the model gives probabilities, ``model.metric_registry.reliabilities``)}, the per-window
    values {metric name: (N,)} for intervals).
    """
    inputs = EvalInputs(pred_xy, true_xy, init_state, torch.as_tensor(maneuver), dt_s, attention, modes_xy,
                        mode_prob, modes_scale, maneuver_prob, fut_mask)
    values = per_window_values(inputs)
    skip = inputs.masked
    out: dict = {"n_windows": int(pred_xy.shape[0])}
    by_name = {m.name: m for m in METRICS}
    for name, v in values.items():
        _set(out, by_name[name].key, aggregate(v, by_name[name].agg, skip))
    per: dict = {}
    for i, man in enumerate(schema.MANEUVERS):
        sel = torch.from_numpy(np.asarray(maneuver) == i)
        entry: dict = {"n": int(sel.sum())}
        for name, v in values.items():
            if by_name[name].per_maneuver:
                _set(entry, by_name[name].key, aggregate(v[sel], by_name[name].agg, skip))
        per[man] = entry
    out["per_maneuver"] = per
    if fut_mask is not None:  # samples whose step at each horizon exists (table L's counts)
        out["n_at"] = {f"{h}s": int(fut_mask[:, horizon_step(h, dt_s)].sum()) for h in HORIZONS_S
                       if 0 <= horizon_step(h, dt_s) < fut_mask.shape[1]}
    rel = reliabilities(inputs)
    if rel:
        out["reliability"] = rel
    return out, values


def _mode_inputs(part: pl.DataFrame, k: int, t_fut: int, path: Path, model: str) -> dict:
    """The mode probabilities (N, K), Laplace scales (N, K, T_f, 2) and maneuver probabilities (N, C) of one
    model's rows ``part`` (sorted by window, mode, step), each only where the model gives them. InputError
    when a window's probabilities are not constant over its steps, do not sum to 1 or are not sorted most
    likely first (the predictions contract)."""
    prob = np.require(part[schema.MODE_PROB].to_numpy().reshape(-1, k, t_fut), requirements="W")  # torch: writable
    if not np.isfinite(prob).all() or (prob < 0).any() or (prob != prob[..., :1]).any():
        raise InputError(path, f"model {model!r}: mode_prob must be finite, >= 0 and the same at every step of a mode")
    prob = prob[..., 0]  # (N, K)
    if (np.abs(prob.sum(1) - 1.0) > PROB_SUM_TOL).any():
        raise InputError(path, f"model {model!r}: mode probabilities of a window do not sum to 1")
    if (np.diff(prob, axis=1) > 0).any():
        raise InputError(path, f"model {model!r}: modes are not numbered most likely first")
    out: dict = {"mode_prob": torch.from_numpy(prob).double() if k > 1 else None}
    sc = part.select(schema.SCALE_X_LOCAL_M, schema.SCALE_Y_LOCAL_M)
    if sc.null_count().sum_horizontal()[0] == 0:
        scale = np.require(sc.to_numpy().reshape(-1, k, t_fut, 2), requirements="W")
        if not (np.isfinite(scale).all() and (scale > 0).all()):
            raise InputError(path, f"model {model!r}: Laplace scales must be finite and > 0")
        out["modes_scale"] = torch.from_numpy(scale).double()
    man = part[schema.MODE_MANEUVER]
    if man.null_count() == 0:
        lat = man.to_numpy().reshape(-1, k, t_fut)[..., 0]
        unknown = set(lat.reshape(-1).tolist()) - set(schema.MANEUVERS)
        if unknown:
            raise InputError(path, f"model {model!r}: unknown mode_maneuver {sorted(unknown)[0]!r}")
        p = np.stack([(prob * (lat == c)).sum(1) for c in schema.MANEUVERS], 1)  # (N, C)
        out["maneuver_prob"] = torch.from_numpy(p).double()
    return out


def _intervals(values: dict[str, dict[str, torch.Tensor]], rows: dict[str, np.ndarray], seed: int) -> dict:
    """{model: {"intervals": {metric: [lo, hi]}, "vs_cv": {metric: {"diff", "ci"}}}} for the metrics with
    ``interval``; the paired difference to CV is taken on the windows both predicted."""
    ref = BASELINE_REFERENCE if BASELINE_REFERENCE in values else None
    out = {}
    for name, vals in values.items():
        entry: dict = {"intervals": {}}
        for m in METRICS:
            if m.interval and m.name in vals:  # windows where the metric is undefined (a missing step) left out
                entry["intervals"][m.name] = list(bootstrap_interval(defined(vals[m.name]), m.agg, seed))
        if ref is not None:
            common, ia, ib = np.intersect1d(rows[name], rows[ref], return_indices=True)
            entry["vs_cv"] = {}
            for m in METRICS:
                if m.interval and m.name in vals and common.size:
                    a, b = vals[m.name][torch.from_numpy(ia)], values[ref][m.name][torch.from_numpy(ib)]
                    both = ~(torch.isnan(a.double()) | torch.isnan(b.double()))
                    if not bool(both.all()):  # the same truth: undefined on the same windows
                        a, b = a[both], b[both]
                    d, lo, hi = paired_interval(a, b, m.agg, seed)
                    entry["vs_cv"][m.name] = {"diff": d, "ci": [lo, hi], "n": int(common.size)}
        out[name] = entry
    return out


def _attention(pred_path: Path, model: str, idx: pl.DataFrame, rows: np.ndarray) -> torch.Tensor | None:
    """(N, L, S, H) attention of ``model`` on the windows ``rows`` (sorted window-row indices into ``idx``) from
    the sidecar beside ``pred_path`` (``pipeline.attention``); None when there is none, it belongs to
    other predictions (stale), or it does not cover every window."""
    from xtrack.pipeline.attention import read_attention, sidecar_path

    side = sidecar_path(pred_path)
    if not side.is_file():
        return None
    df, meta = read_attention(side)
    io.refuse_non_finite(df, side, [schema.WEIGHT], ident=(*KEYS, schema.LAYER, schema.HEAD))
    if meta.get("predictions") not in (None, io.hash_file(pred_path)):
        print(f"warning: {side}: written with other predictions than {pred_path.name}; attention not evaluated",
              file=sys.stderr)
        return None
    df = df.filter(pl.col(schema.MODEL) == model).join(idx, on=KEYS, how="inner")
    L, H, S = int(meta["layers"]), int(meta["heads"]), int(meta.get("slots", schema.N_SLOTS))
    if df.height != rows.size * L * H * S:
        return None
    df = df.sort(_ROW, schema.LAYER, schema.HEAD, schema.SLOT)
    if not np.array_equal(df[_ROW].to_numpy().reshape(-1, L * H * S)[:, 0], rows):
        return None
    w = df[schema.WEIGHT].to_numpy().reshape(rows.size, L, H, S).transpose(0, 1, 3, 2)  # (N, L, S, H)
    return torch.from_numpy(np.ascontiguousarray(w))


#: models named NAME@seedS are the seeds of NAME (``xtrack crossval --seeds``)
SEED_SEP = "@seed"


def _seed_spread(models: list[dict]) -> dict:
    """{NAME: {"seeds": [...], metric: {"mean", "std", "min", "max"}}} over the seeds of every model
    reported as NAME@seedS (two seeds or more); the metrics are those with bootstrap intervals."""
    groups: dict[str, list[dict]] = {}
    for m in models:
        base, sep, seed = m["model"].rpartition(SEED_SEP)
        if sep and seed.isdigit():
            groups.setdefault(base, []).append(m)
    out = {}
    for base, ms in sorted(groups.items()):
        if len(ms) < 2:
            continue
        entry: dict = {"seeds": sorted(int(m["model"].rpartition(SEED_SEP)[2]) for m in ms)}
        for met in METRICS:
            vals = [get_path(m, met.key) for m in ms]
            if met.interval and all(v is not None for v in vals):
                v = np.asarray(vals, dtype=np.float64)
                entry[met.name] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)), "min": float(v.min()),
                                   "max": float(v.max())}
        out[base] = entry
    return out


def resolve_protocol(protocol: str | None, meta: dict, windows: Path) -> str:
    """The report's protocol: ``protocol``, or the windows' own; InputError for an unknown one, or cslstm on
    windows of another sample set."""
    own = meta.get("protocol", schema.PROTOCOL_PAPER)
    protocol = own if protocol is None else protocol
    if protocol not in schema.PROTOCOLS:
        raise InputError("--protocol", f"unknown protocol {protocol!r}; expected one of {', '.join(schema.PROTOCOLS)}")
    if protocol == schema.PROTOCOL_CSLSTM and own != schema.PROTOCOL_CSLSTM:
        raise InputError(windows, "--protocol cslstm needs windows of the literature's sample set (xtrack balance "
                                  "--protocol cslstm, then window); these are the paper's balanced windows")
    return protocol


def compute(pred_paths: list[str | Path], windows: str | Path, protocol: str | None = None) -> dict:
    """Metrics report (a dict, not yet rounded) of the predictions files against ``windows``."""
    from xtrack.pipeline.windows import load_windows, read_windows_meta

    pred_paths = [Path(p) for p in pred_paths]
    windows = Path(windows)
    if not pred_paths:
        raise InputError(None, "no predictions files given")
    protocol = resolve_protocol(protocol, read_windows_meta(windows), windows)
    preds = _read_predictions(pred_paths)
    batch, index, meta = load_windows(windows, None)
    dt_s = float(meta.get("dt_s", batch.dt_s))
    t_fut = batch.t_fut
    idx = index.select(KEYS).with_row_index(_ROW).with_columns(pl.col(_ROW).cast(pl.Int64))
    if idx.select(KEYS).is_duplicated().any():
        raise InputError(windows, "windows are not unique on (recording_id, track_id, t0_frame)")
    joined = preds.join(idx, on=KEYS, how="left")

    orphan = joined.filter(pl.col(_ROW).is_null())
    if orphan.height:
        first = orphan.row(0, named=True)
        raise InputError(pred_paths[first[_FILE]], f"{orphan.height} prediction row(s) have no window in "
                         f"{windows} (e.g. recording {first[schema.RECORDING_ID]}, track "
                         f"{first[schema.TRACK_ID]}, t0_frame {first[schema.T0_FRAME]})")
    bad_step = joined.filter((pl.col(schema.STEP) < 1) | (pl.col(schema.STEP) > t_fut))
    if bad_step.height:
        raise InputError(pred_paths[bad_step[_FILE][0]], f"step outside 1..{t_fut} (e.g. {bad_step[schema.STEP][0]})")
    bad_mode = joined.filter(pl.col(schema.MODE) < 0)
    if bad_mode.height:
        raise InputError(pred_paths[bad_mode[_FILE][0]], f"negative mode number (e.g. {bad_mode[schema.MODE][0]})")
    dup = joined.select(schema.MODEL, _ROW, schema.MODE, schema.STEP).is_duplicated()
    if dup.any():
        r = joined.filter(dup).row(0, named=True)
        raise InputError(pred_paths[r[_FILE]], f"model {r[schema.MODEL]!r} predicts the same window step "
                         "more than once (same model name in two files? use predict --name)")
    # K modes per model: every window must have each of the modes 0..K-1 at every step
    n_modes = joined.group_by(schema.MODEL).agg((pl.col(schema.MODE).max() + 1).alias("_k"))
    counts = (joined.group_by(schema.MODEL, _ROW).agg(pl.len().alias("n"), pl.col(_FILE).first())
              .join(n_modes, on=schema.MODEL))
    short = counts.filter(pl.col("n") != t_fut * pl.col("_k"))
    if short.height:
        r = short.row(0, named=True)
        raise InputError(pred_paths[r[_FILE]], f"model {r[schema.MODEL]!r} has incomplete predictions for "
                         f"{short.height} window(s) (expected {t_fut} steps for each of its {r['_k']} mode(s))")

    maneuver_all = batch.maneuver.numpy()
    models = []
    window_sets = {}
    values = {}
    for name in sorted(joined[schema.MODEL].unique().to_list()):  # loop over models, not rows
        part = joined.filter(pl.col(schema.MODEL) == name).sort(_ROW, schema.MODE, schema.STEP)
        k = int(n_modes.filter(pl.col(schema.MODEL) == name)["_k"][0])
        path = pred_paths[int(part[_FILE][0])]
        # polars hands out read-only views; torch warns on (and must not write through) those
        rows = np.require(part[_ROW].to_numpy().reshape(-1, k * t_fut)[:, 0], requirements="W")
        xy = np.require(part.select(schema.X_LOCAL_M, schema.Y_LOCAL_M).to_numpy().reshape(-1, k, t_fut, 2),
                        requirements="W")
        r = torch.from_numpy(rows)
        att = _attention(path, name, idx, rows)
        modes = _mode_inputs(part, k, t_fut, path, name)
        m, values[name] = model_metrics(torch.from_numpy(xy[:, 0]).double(), batch.fut_xy[r].double(),
                                        batch.init_state[r].double(), maneuver_all[rows], dt_s, att,
                                        modes_xy=torch.from_numpy(xy).double() if k > 1 else None,
                                        fut_mask=None if batch.fut_mask is None else batch.fut_mask[r], **modes)
        models.append({"model": name, **m})
        window_sets[name] = rows
    for m in models:
        m.update(_intervals(values, window_sets, BOOTSTRAP_SEED)[m["model"]])
    caps = time_caps(pred_paths)
    for m in models:
        if m["model"] in caps:
            m["time_cap"] = caps[m["model"]]
    spread = _seed_spread(models)
    sets = list(window_sets.values())
    same = all(len(s) == len(sets[0]) and np.array_equal(s, sets[0]) for s in sets)
    if not same:
        sizes = ", ".join(f"{k}: {len(v)}" for k, v in window_sets.items())
        print(f"warning: models cover different window sets ({sizes}); each is evaluated on its own set, "
              "so the tables are not directly comparable", file=sys.stderr)
    return {"windows": {"file": windows.name, "hash": io.hash_file(windows)}, "dt_s": dt_s,
            "horizons_s": list(HORIZONS_S), "same_window_set": same, "protocol": protocol,
            "bootstrap": {"samples": BOOTSTRAP_SAMPLES, "seed": BOOTSTRAP_SEED, "level": 0.95,
                          "reference": BASELINE_REFERENCE},
            "models": models, **({"seed_spread": spread} if spread else {})}


def evaluate(pred_paths: list[str | Path], windows: str | Path, out: str | Path,
             protocol: str | None = None) -> tuple[dict, str]:
    """Compute the report and write it into the directory ``out``. Returns (rounded report, markdown).
    ``protocol``: "paper" or "cslstm" (module docstring; None: the windows' own).

    ``out`` must be absent, empty or an earlier report (its ``io.MANIFEST`` says so); only the report's own
    files are replaced, each atomically, and nothing else in the directory is touched."""
    out = Path(out)
    check_report_output(out, inputs=[*map(Path, pred_paths), Path(windows)])
    report = _round(compute(pred_paths, windows, protocol))
    n = max((m["n_windows"] for m in report["models"]), default=0)
    if n < FEW_WINDOWS:
        print(f"warning: {windows}: the report scores {n} window(s); with fewer than {FEW_WINDOWS} its figures "
              "are mostly noise (see the intervals of Table D); `xtrack crossval` scores every window once",
              file=sys.stderr)
    return report, write_report(report, out)
