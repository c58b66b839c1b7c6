"""`xtrack crossval`: grouped N-fold cross-validation for data sets too small for one leak-free split.

On the real US-101 scenes one map index (``USA_US101-22``) holds about 90 % of all lane changes, so any
single split by map index leaves either train or test almost without lane changes. Cross-validation over
the map-index groups tests every group exactly once with a model that never saw it:

    for fold k in 0..N-1:   balance --folds N --fold k  (test = fold k, val = fold k+1, train = the rest)
                            window -> train each learned model (early stopping on its val fold)
                            predict the test fold with every model
    then                    the test windows of all folds are concatenated into ``test_windows.parquet``
                            (the whole balanced set, each window once) and every model's fold predictions
                            into ``predictions/<model>.parquet``, and ``evaluate`` scores them together.

Layout of ``WORKDIR``: ``fold<k>/`` (scenarios, windows, runs, predictions of fold k), ``test_windows.parquet``,
``predictions/``, ``report/``. Every artifact is stamped like `xtrack run`'s, so a re-run skips what is done.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import polars as pl

from xtrack.orchestrate.executor import Stage, execute
from xtrack.orchestrate.run import (
    DEFAULT_MODELS,
    check_evaluate,
    check_models,
    check_workdir,
    model_names,
    model_stages,
)
from xtrack.pipeline import io, schema
from xtrack.pipeline.balance import BalanceConfig
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.train_config import TrainConfig
from xtrack.pipeline.window import WindowConfig


@dataclass(frozen=True)
class CrossvalConfig:
    """folds: N (>= 3); models: presets and physics baselines. ``balance`` / ``window`` / ``train`` are the
    stages' own configs (``balance.folds`` / ``fold`` and ``train.model`` are set per fold and model)."""

    derived: str
    workdir: str
    folds: int = 5
    models: tuple[str, ...] = DEFAULT_MODELS
    #: training seeds of every learned model (None: the train config's seed); with several, each seed is
    #: reported as NAME@seedS and the report adds the spread over seeds
    seeds: tuple[int, ...] | None = None
    # anchors every 0.1 s: the data sets cross-validation is for are small
    balance: BalanceConfig = field(default_factory=lambda: BalanceConfig(stride_s=0.1))
    window: WindowConfig = field(default_factory=WindowConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def _merge_windows(paths: list[Path], out: Path) -> None:
    """Concatenate the test rows of every fold's windows file (same shapes and recordings)."""
    frames, meta = [], None
    for p in paths:
        df, m = io.read_parquet(p, what="windows artifact")
        meta = meta or m
        if m.get("array_shapes") != meta.get("array_shapes"):
            raise InputError(p, "fold windows differ in array shapes")
        frames.append(df.filter(pl.col(schema.SPLIT) == "test"))
    merged = pl.concat(frames).sort(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME)
    merged = merged.with_columns(pl.int_range(merged.height, dtype=pl.Int64).alias(schema.SCENARIO_ID))
    io.write_parquet(merged, out, dict(meta, crossval={"folds": len(paths)}))


def _merge_predictions(paths: list[Path], out: Path) -> None:
    df = pl.concat([pl.read_parquet(p) for p in paths], how="diagonal_relaxed")
    io.write_parquet(df.sort(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME, schema.MODE, schema.STEP), out,
                     {"stage": "predict", "crossval": [os.path.relpath(p, out.parent) for p in paths]})  # workdir-relative


def crossval(cfg: CrossvalConfig) -> dict[str, str]:
    from xtrack.pipeline.balance import balance
    from xtrack.pipeline.evaluate import evaluate
    from xtrack.pipeline.window import window

    check_models(cfg.models)
    derived, wd = Path(cfg.derived), Path(cfg.workdir)
    io.read_meta(derived)  # clear error for a missing / non-Parquet input before anything is created
    b0 = replace(cfg.balance, folds=cfg.folds)
    b0.validate()
    w_cfg = cfg.window.validate()
    check_workdir(wd)

    def out(path: Path, stage: str, what: str):
        return lambda: io.check_output(path, stage, what, inputs=[derived])
    stages: list[Stage] = []
    fold_windows: list[Path] = []
    names = [n for n, _, _ in model_names(cfg.models, cfg.seeds or (cfg.train.seed,))]
    fold_preds: dict[str, list[Path]] = {n: [] for n in names}
    for k in range(cfg.folds):
        fd = wd / f"fold{k}"
        b_cfg = replace(b0, fold=k)
        scen, win = fd / "scenarios.parquet", fd / "windows.parquet"
        fold_windows.append(win)
        stages += [
            Stage(f"balance:fold{k}", scen, {"derived": derived}, asdict(b_cfg),
                  lambda b_cfg=b_cfg, scen=scen: balance(derived, scen, b_cfg),
                  check=out(scen, "balance", "scenarios table")),
            Stage(f"window:fold{k}", win, {"derived": derived, "scenarios": scen}, asdict(w_cfg),
                  lambda scen=scen, win=win: window(derived, scen, win, w_cfg),
                  check=out(win, "window", "windows file")),
        ]
        m_stages, paths = model_stages(cfg.models, win, fd / "runs", fd / "predictions", cfg.train, f":fold{k}",
                                       cfg.seeds)
        stages += m_stages
        for n, pth in zip(names, paths):
            fold_preds[n].append(pth)
    test_windows = wd / "test_windows.parquet"
    stages.append(Stage("merge:windows", test_windows, {f"fold{k}": p for k, p in enumerate(fold_windows)}, {},
                        lambda: _merge_windows(fold_windows, test_windows),
                        check=out(test_windows, "window", "windows file")))
    merged: list[Path] = []
    for m, paths in fold_preds.items():
        pred = wd / "predictions" / f"{m}.parquet"
        merged.append(pred)
        stages.append(Stage(f"merge:{m}", pred, {f"fold{k}": p for k, p in enumerate(paths)}, {},
                            lambda paths=paths, pred=pred: _merge_predictions(paths, pred),
                            check=out(pred, "predict", "predictions file")))
    report = wd / "report"

    def _eval() -> None:
        _, md = evaluate(merged, test_windows, report)
        print(md)

    stages.append(Stage("evaluate", report, {"windows": test_windows} | {p.stem: p for p in merged},
                        {"models": list(cfg.models)}, _eval, is_dir=True, check=lambda: check_evaluate(report)))
    return execute(stages)  # (every writer creates its folders: nothing exists before the checks pass)
