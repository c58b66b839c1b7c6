"""`xtrack run` (every stage, skipping unchanged ones), `xtrack demo` (simulate + run) and `xtrack crossval`."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.cli.options import option
from xtrack.orchestrate.crossval import CrossvalConfig, parse_seeds
from xtrack.orchestrate.run import DEFAULT_MODELS, DEMO_MODELS, DemoConfig
from xtrack.pipeline.balance import BalanceConfig
from xtrack.pipeline.ingest import FORMATS
from xtrack.pipeline.sim.config import SimConfig
from xtrack.pipeline.train_config import TrainConfig

_MODELS_HELP = ("comma-separated presets and baselines (`xtrack models` lists them); 'pretrained' = the shipped "
                "model, predicted without training")
_INIT_HELP = ("start every learned model from this run / checkpoint / 'pretrained' (must be of that model), or "
              "'none' (random start)")
_EACH = "each preset's recipe, see `xtrack models`"
_B, _T, _D = BalanceConfig(), TrainConfig(), DemoConfig()
_CV = CrossvalConfig(derived="", workdir="")  # its defaults, for the help
_CAP_HELP = ("wall-clock safety net per learned model{}: a training it ends stops at a mini-batch boundary, says so "
             "and is marked in the report, and its result then depends on the machine's speed (budget training "
             "with --epochs instead)")


def _models(s: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in s.split(",") if m.strip())


def _train_cfg(base: TrainConfig, **opts) -> TrainConfig:
    """``base`` with the options the user gave (None = keep the config's / preset recipe's value)."""
    return replace(base, **{k: v for k, v in opts.items() if v is not None})


@app.command("run")
@guarded
def run_cmd(
    source: Annotated[list[Path], typer.Option("--source", help="raw input file or directory (repeatable)")],
    fmt: Annotated[str, typer.Option("--format", help=" | ".join(FORMATS))],
    workdir: Annotated[Path, typer.Option("--workdir", help="directory for every artifact")],
    models: Annotated[str, typer.Option("--models", help=_MODELS_HELP)] = ",".join(DEFAULT_MODELS),
    epochs: Annotated[int | None, option(TrainConfig, "epochs", help="training epochs per learned model",
                                         default="its recipe")] = None,
    max_minutes: Annotated[float | None, option(TrainConfig, "max_minutes", help=_CAP_HELP.format(""),
                                                default="none")] = None,
    seed: Annotated[int, option(TrainConfig, "seed", help="seed of splits, balancing and training")] = _T.seed,
    workers: Annotated[int, typer.Option("--workers", "-j", min=1, help="processes for per-recording stages")] = 1,
    device: Annotated[str, option(TrainConfig, "device")] = _T.device,
    segment_s: Annotated[float, option(BalanceConfig, "segment_s",
                                       help="time-segment length of the leak-free split groups, seconds")] = _B.segment_s,
    init: Annotated[str | None, option(TrainConfig, "init", help=_INIT_HELP, default=_EACH)] = None,
) -> None:
    """Run ingest -> derive -> balance -> window -> train -> predict -> evaluate -> viz into WORKDIR.

    A stage whose inputs (content hashes) and config are unchanged is skipped; a failed stage leaves the
    earlier artifacts in place and removes the later ones.
    """
    from xtrack.orchestrate.run import RunConfig, run

    cfg = RunConfig(source=tuple(str(s) for s in source), fmt=fmt, workdir=str(workdir), models=_models(models),
                    workers=workers, balance=replace(_B, seed=seed, segment_s=segment_s),
                    train=_train_cfg(_T, seed=seed, device=device, epochs=epochs, max_minutes=max_minutes, init=init))
    run(cfg)
    _summary(workdir)


@app.command("demo")
@guarded
def demo_cmd(
    workdir: Annotated[Path, typer.Option("--workdir", help="directory for every artifact")] = Path("xtrack-demo"),
    minutes: Annotated[float, option(SimConfig, "minutes", help="simulated recording length, minutes")] = _D.minutes,
    epochs: Annotated[int, option(TrainConfig, "epochs", help="training epochs per learned model",
                                  default=str(_D.epochs), show_default=False)] = _D.epochs,
    max_minutes: Annotated[float, option(TrainConfig, "max_minutes", help=_CAP_HELP.format(""),
                                         default=f"{_D.max_minutes:g}", show_default=False)] = _D.max_minutes,
    models: Annotated[str, typer.Option("--models", help=_MODELS_HELP)] = ",".join(DEMO_MODELS),
    seed: Annotated[int, option(TrainConfig, "seed", help="seed of the simulation, splits and training")] = _T.seed,
) -> None:
    """The built-in default: simulate a SUMO highway (highD format) and run every stage on it.

    Training is budgeted in epochs, so the table is the same on any machine: about a minute and a half on 2
    idle cores, longer when other jobs share them. A second call reuses every unchanged artifact.
    """
    from xtrack.orchestrate.run import demo

    demo(workdir, replace(_D, minutes=minutes, epochs=epochs, max_minutes=max_minutes), _models(models), seed)
    _summary(workdir)


def _summary(workdir: Path) -> None:
    """The result on stdout, once: the report's tables, where the report and the recording are."""
    md = workdir / "report" / "metrics.md"
    if md.exists():
        print(md.read_text())
    print(f"report: {workdir / 'report'}")
    if (workdir / "report_val").is_dir():
        print(f"validation report (to choose settings on): {workdir / 'report_val'}")
    rrd = workdir / "viz.rrd"
    if rrd.exists():
        print(f"rerun recording: {rrd}  (open with: rerun {rrd})")


@app.command("crossval")
@guarded
def crossval_cmd(
    derived: Annotated[Path, typer.Argument(help="derived.parquet from `xtrack derive`")],
    workdir: Annotated[Path, typer.Option("--workdir", help="directory for every fold's artifacts")],
    folds: Annotated[int | None, option(CrossvalConfig, "folds", default=str(_CV.folds))] = None,
    models: Annotated[str, typer.Option("--models", help=_MODELS_HELP)] = ",".join(DEFAULT_MODELS),
    stride_s: Annotated[float | None, option(BalanceConfig, "stride_s", default=f"{_CV.balance.stride_s:g}")] = None,
    balance_train: Annotated[bool, typer.Option("--balance-train/--all-train",
                                                help="balance the train folds too, or keep every train candidate")] = _B.balance_train,
    epochs: Annotated[int | None, option(TrainConfig, "epochs", help="training epochs per model and fold",
                                         default="its recipe")] = None,
    max_minutes: Annotated[float | None, option(TrainConfig, "max_minutes", help=_CAP_HELP.format(" and fold"),
                                                default="none")] = None,
    seed: Annotated[int, option(TrainConfig, "seed", help="seed of fold assignment, balancing and training")] = _T.seed,
    seeds: Annotated[str | None, option(CrossvalConfig, "seeds")] = None,
    init: Annotated[str | None, option(TrainConfig, "init", help=_INIT_HELP, default=_EACH)] = None,
    device: Annotated[str, option(TrainConfig, "device")] = _T.device,
    min_val_windows: Annotated[int | None, option(
        TrainConfig, "min_val_windows", help="with fewer validation windows a run trains all epochs and keeps the "
        "last; above every fold's validation size, no run picks its epoch on them", default=_EACH)] = None,
    min_epoch_steps: Annotated[int | None, option(TrainConfig, "min_epoch_steps", default=_EACH)] = None,
    val_report: Annotated[bool, option(CrossvalConfig, "val_report", "--val-report")] = _CV.val_report,
    protocol: Annotated[str | None, option(CrossvalConfig, "protocol", "--protocol",
                                           default=CrossvalConfig.protocol)] = None,
) -> None:
    """Grouped N-fold cross-validation: every split group (map index / time segment) is tested exactly once
    by models that never saw it; the test folds together are the balanced set, evaluated in one report."""
    from xtrack.orchestrate.crossval import crossval

    base = CrossvalConfig(derived=str(derived), workdir=str(workdir))
    b = replace(base.balance, seed=seed, balance_train=balance_train,
                **({} if stride_s is None else {"stride_s": stride_s}))
    cfg = replace(base, models=_models(models), balance=b, **({} if folds is None else {"folds": folds}),
                  seeds=None if seeds is None else parse_seeds(seeds), val_report=val_report,
                  **({} if protocol is None else {"protocol": protocol.lower()}),
                  train=_train_cfg(base.train, seed=seed, device=device, epochs=epochs, max_minutes=max_minutes,
                                   init=init, min_val_windows=min_val_windows, min_epoch_steps=min_epoch_steps))
    crossval(cfg)
    _summary(workdir)
