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

With ``protocol="cslstm"`` (``--protocol cslstm``) every fold also builds the literature's sample set
(``balance --protocol cslstm --cslstm-split groups``: every frame with 3 s of history, CS-LSTM's labels, each
sample in the split of its map segment in this fold) into ``fold<k>/{scenarios,windows}_cslstm.parquet``; the
learned models train (and pick their epoch) on it, as the baselines' papers train, and every model predicts
both test sets: ``report/`` holds the paper's tables on the balanced windows, ``report_cslstm/`` table L over
every sample of the test folds (``test_windows_cslstm.parquet``, ``predictions_cslstm/``).

With ``val_report`` (``--val-report``) every fold's models also predict the fold's *validation* split,
and ``val_windows.parquet``, ``predictions_val/`` and ``report_val/`` score them the same way: each fold is
validation once, so this is the report to choose settings on (the test report is for the final figure). A
run that picked its epoch on its validation windows (at least ``min_val_windows`` of them) is flattered by
that report; the evaluate stage names such runs, and ``--min-val-windows`` above every validation fold's
size makes every run train all its epochs so that no training decision saw the windows it is scored on.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import polars as pl

from xtrack.model.config_fields import choice_problem, setting
from xtrack.orchestrate.executor import Stage, execute
from xtrack.orchestrate.run import (
    DEFAULT_MODELS,
    check_evaluate,
    check_models,
    check_workdir,
    model_names,
    model_stages,
    predict_stages,
)
from xtrack.pipeline import io, predictions, schema
from xtrack.pipeline import window as window_stage
from xtrack.pipeline.balance import MAX_FOLDS, BalanceConfig, fold_sizes
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.split_groups import MIN_FOLDS, fold_problem
from xtrack.pipeline.train_config import TrainConfig
from xtrack.pipeline.window import WindowConfig


@dataclass(frozen=True)
class CrossvalConfig:
    """folds: N (>= 3); models: presets and physics baselines. ``balance`` / ``window`` / ``train`` are the
    stages' own configs (``balance.folds`` / ``fold`` and ``train.model`` are set per fold and model)."""

    derived: str
    workdir: str
    # help and bounds are the command line's too (``cli.options``)
    folds: int = setting(5, "number of group folds", lo=MIN_FOLDS, hi=MAX_FOLDS)
    models: tuple[str, ...] = DEFAULT_MODELS
    #: training seeds of every learned model (None: the train config's seed); with several, each seed is
    #: reported as NAME@seedS and the report adds the spread over seeds
    seeds: tuple[int, ...] | None = setting(
        None, "training seeds, e.g. 0,1,2: every learned model is trained once per seed (reported as NAME@seedS) "
        "and the report adds the spread over seeds", unset="--seed")
    # anchors every 0.1 s: the data sets cross-validation is for are small
    balance: BalanceConfig = field(default_factory=lambda: BalanceConfig(stride_s=0.1))
    window: WindowConfig = field(default_factory=WindowConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    #: also predict and score every fold's validation split (``report_val/``, module docstring)
    val_report: bool = setting(False, "also predict every fold's validation split and score it in report_val/ "
                               "(the report to choose settings on)")
    #: the samples the learned models train on: "paper" (the fold's windows) or "cslstm" (the literature's
    #: sample set of the same folds, scored in both protocols; module docstring)
    protocol: str = setting(
        schema.PROTOCOL_PAPER, "samples the learned models train on: paper (the fold's balanced windows) or cslstm "
        "(the literature's every-frame set of the same folds, as the baselines' papers train; scored in report/ on "
        "the balanced windows and in report_cslstm/ as table L over every sample)", choices=schema.PROTOCOLS)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0,1,2"`` -> (0, 1, 2), :attr:`CrossvalConfig.seeds` (``--seeds``); InputError unless they are
    distinct non-negative integers."""
    try:
        out = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        out = ()
    if not out or min(out) < 0 or len(set(out)) != len(out):
        raise InputError("--seeds", f"expected distinct non-negative integers like 0,1,2, got {text!r}")
    return out


def _selected_on_val(fold_windows: list[Path], runs: list[tuple[int, Path]]) -> list[str]:
    """"fold k: NAME" for every trained run (fold k, run directory) that picked its epoch on its
    validation split, i.e. had at least its recipe's ``min_val_windows`` validation windows."""
    # imported here: pipeline.windows imports torch (~4 CPU s), and the CLI imports this module for every
    # command, the data stages included
    from xtrack.pipeline.windows import read_windows_rows

    val_counts = [read_windows_rows(p, [schema.SPLIT])[0].filter(pl.col(schema.SPLIT) == "val").height
                  for p in fold_windows]
    out = []
    for k, run in runs:
        n_val = val_counts[k]
        min_val = json.loads((run / "train_config.json").read_text())["train"]["min_val_windows"]
        if n_val and n_val >= min_val:
            out.append(f"fold {k}: {run.name} ({n_val} validation windows >= min_val_windows {min_val})")
    return out


def crossval(cfg: CrossvalConfig) -> dict[str, str]:
    from xtrack.pipeline.balance import balance
    from xtrack.pipeline.window import window

    check_models(cfg.models)
    bad = choice_problem(cfg)  # --protocol
    if bad:
        raise InputError(f"--{bad[0]}", bad[1])
    lit = cfg.protocol == schema.PROTOCOL_CSLSTM
    derived, wd = Path(cfg.derived), Path(cfg.workdir)
    io.read_meta(derived)  # clear error for a missing / non-Parquet input before anything is created
    b0 = replace(cfg.balance, folds=cfg.folds)
    b0.validate()
    w_cfg = cfg.window.validate()
    check_workdir(wd)

    def out(path: Path, stage: str, what: str):
        return lambda: io.check_output(path, stage, what, inputs=[derived])
    stages: list[Stage] = []
    seeds = cfg.seeds or (cfg.train.seed,)
    named = model_names(cfg.models, seeds)
    names = [n for n, _, _ in named]
    # per scored sample set ("" = the paper's windows, "_cslstm" = the literature's): the folds' windows
    # files and every model's (test, val) prediction files per fold
    sets = ("", "_cslstm") if lit else ("",)
    fold_windows: dict[str, list[Path]] = {p: [] for p in sets}
    preds: dict[tuple[str, str], dict[str, list[Path]]] = {(p, sp): {n: [] for n in names}
                                                           for p in sets for sp in ("test", "val")}
    for k in range(cfg.folds):
        fd = wd / f"fold{k}"
        b_cfg = replace(b0, fold=k)
        for p in sets:
            bp = b_cfg if not p else replace(b_cfg, protocol=schema.PROTOCOL_CSLSTM,
                                             cslstm_split=schema.CSLSTM_SPLIT_GROUPS)
            scen, win = fd / f"scenarios{p}.parquet", fd / f"windows{p}.parquet"
            fold_windows[p].append(win)
            stages += [
                Stage(f"balance:fold{k}{p}", scen, {"derived": derived}, asdict(bp),
                      lambda bp=bp, scen=scen: balance(derived, scen, bp),
                      check=out(scen, "balance", "scenarios table")),
                Stage(f"window:fold{k}{p}", win, {"derived": derived, "scenarios": scen}, asdict(w_cfg),
                      lambda scen=scen, win=win: window(derived, scen, win, w_cfg),
                      check=out(win, window_stage.STAGE, window_stage.WHAT)),
            ]
        win, train_win = fold_windows[""][k], fold_windows[sets[-1]][k]
        m_stages, paths = model_stages(cfg.models, win, fd / "runs", fd / "predictions", cfg.train, f":fold{k}",
                                       cfg.seeds, train_windows=train_win)
        stages += m_stages
        for n, pth in zip(names, paths):
            preds["", "test"][n].append(pth)
        for p in sets:
            for split in ("test", "val")[:1 + cfg.val_report]:
                if (p, split) == ("", "test"):
                    continue
                tag = p + ("" if split == "test" else "_val")
                v_stages, paths = predict_stages(cfg.models, fold_windows[p][k], fd / "runs", fd / f"predictions{tag}",
                                                 seeds, split, f":fold{k}{p}")
                stages += v_stages
                for n, pth in zip(names, paths):
                    preds[p, split][n].append(pth)
    trained = [(k, wd / f"fold{k}" / "runs" / n) for k in range(cfg.folds) for n, _, s in named if s is not None]
    train_windows = fold_windows[sets[-1]]  # what the runs picked their epochs on
    for p in sets:
        for split in ("test", "val")[:1 + cfg.val_report]:
            stages += _scored(wd, split, p + ("" if split == "test" else "_val"), fold_windows[p], preds[p, split],
                              cfg.models, out, (lambda: _selected_on_val(train_windows, trained))
                              if split == "val" else None, windows_name=f"{split}_windows{p}.parquet")
    # every fold needs windows (each is test once, val once, train otherwise): checked with the stages' checks
    # (after the output paths, before anything runs), not when fold k finds its split empty after the
    # others were written
    last, path_check = stages[-1], stages[-1].check

    def check_last() -> None:
        if path_check is not None:
            path_check()
        why = fold_problem(fold_sizes(derived, b0))
        if why is not None:
            raise InputError("--folds", why)

    last.check = check_last
    return execute(stages)  # (every writer creates its folders: nothing exists before the checks pass)


def _scored(wd: Path, split: str, tag: str, fold_windows: list[Path], fold_preds: dict[str, list[Path]],
            models: tuple[str, ...], out, flattered=None, windows_name: str | None = None) -> list[Stage]:
    """Stages that merge the folds' ``split`` windows and predictions and evaluate them: ``windows_name``
    (default ``<split>_windows.parquet``), ``predictions<tag>/``, ``report<tag>/``. ``flattered()``: runs to
    name as having picked their epoch on the scored windows."""
    from xtrack.pipeline.evaluate import evaluate

    windows = wd / (windows_name or f"{split}_windows.parquet")
    stages = [Stage(f"merge:windows{tag}", windows, {f"fold{k}": p for k, p in enumerate(fold_windows)}, {},
                    lambda: window_stage.merge_windows(fold_windows, windows, split),
                    check=out(windows, window_stage.STAGE, window_stage.WHAT))]
    merged: list[Path] = []
    for m, paths in fold_preds.items():
        pred = wd / f"predictions{tag}" / f"{m}.parquet"
        merged.append(pred)
        stages.append(Stage(f"merge:{m}{tag}", pred, {f"fold{k}": p for k, p in enumerate(paths)}, {},
                            lambda paths=paths, pred=pred: predictions.merge_predictions(paths, pred),
                            check=out(pred, predictions.STAGE, predictions.WHAT)))
    report = wd / f"report{tag}"

    def _eval() -> None:
        evaluate(merged, windows, report)  # (the CLI prints the test report once, when everything ran)
        for line in flattered() if flattered else []:
            print(f"note: {line}: it picked its epoch on these validation windows, so this report flatters it "
                  "(--min-val-windows above every validation fold's size trains all epochs)", file=sys.stderr)

    stages.append(Stage(f"evaluate{tag}", report, {"windows": windows} | {p.stem: p for p in merged},
                        {"models": list(models)}, _eval, is_dir=True, check=lambda: check_evaluate(report)))
    return stages
