"""Commands ``train``, ``predict`` and ``evaluate`` (thin: parse options, build a config, call the stage)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, fail, guarded
from xtrack.cli.options import deprecated, given, option
from xtrack.model.constants import PHYSICS_BASELINES, PRETRAINED
from xtrack.pipeline.errors import InputError, reports_errors
from xtrack.pipeline.predict_config import PredictConfig
from xtrack.pipeline.schema import PROTOCOLS
from xtrack.pipeline.train_config import TrainConfig, TrainRuntime


@app.command("train")
@guarded
def train_cmd(
    windows: Annotated[Path, typer.Argument(help="windows.parquet from the window stage")],
    out: Annotated[Path, typer.Option("--out", "-o", help="run directory, e.g. runs/NAME")],
    model: Annotated[str | None, option(TrainConfig, "model", "--model", default=TrainConfig.model)] = None,
    init: Annotated[str | None, option(TrainConfig, "init", "--init")] = None,
    modes: Annotated[int | None, option(TrainConfig, "modes")] = None,
    mode_kind: Annotated[str | None, option(TrainConfig, "mode_kind")] = None,
    epochs: Annotated[int | None, option(TrainConfig, "epochs")] = None,
    batch_size: Annotated[int | None, option(TrainConfig, "batch_size")] = None,
    lr: Annotated[float | None, option(TrainConfig, "lr")] = None,
    optimizer: Annotated[str | None, option(TrainConfig, "optimizer")] = None,
    weight_decay: Annotated[float | None, option(TrainConfig, "weight_decay")] = None,
    grad_clip: Annotated[float | None, option(TrainConfig, "grad_clip")] = None,
    schedule: Annotated[str | None, option(TrainConfig, "schedule")] = None,
    warmup_frac: Annotated[float | None, option(TrainConfig, "warmup_frac")] = None,
    mirror_p: Annotated[float | None, option(TrainConfig, "mirror_p")] = None,
    sampling: Annotated[str | None, option(TrainConfig, "sampling")] = None,
    patience: Annotated[int | None, option(TrainConfig, "patience")] = None,
    min_val_windows: Annotated[int | None, option(TrainConfig, "min_val_windows")] = None,
    min_epoch_steps: Annotated[int | None, option(TrainConfig, "min_epoch_steps")] = None,
    epoch_steps: Annotated[int | None, option(TrainConfig, "epoch_steps")] = None,
    lr_decay: Annotated[float | None, option(TrainConfig, "lr_decay")] = None,
    ema_epochs: Annotated[float | None, option(TrainConfig, "ema_epochs")] = None,
    seed: Annotated[int | None, option(TrainConfig, "seed", default=str(TrainConfig.seed))] = None,
    device: Annotated[str | None, option(TrainConfig, "device", default=TrainConfig.device)] = None,
    max_minutes: Annotated[float | None, option(TrainConfig, "max_minutes")] = None,
    precision: Annotated[str, option(TrainRuntime, "precision")] = TrainRuntime.precision,
    nproc: Annotated[int, option(TrainRuntime, "nproc")] = TrainRuntime.nproc,
    resume: Annotated[bool, typer.Option("--resume", help="continue the run in --out from last.pt")] = False,
    allow_other_data: Annotated[bool, typer.Option(
        "--allow-other-data", help="with --resume: continue on another windows file than the run's")] = False,
) -> None:
    """Train a model on the train split; early stopping on validation ADE; best.pt / last.pt in --out."""
    from dataclasses import replace

    from xtrack.pipeline.train import train

    opts = given(TrainConfig, locals())
    # Unset options keep TrainConfig's own defaults (one place); the set ones tell --resume what the user set.
    cfg = replace(TrainConfig(), **opts)
    runtime = TrainRuntime(precision=precision, nproc=nproc).validate()
    if runtime.nproc > 1:
        _launch(runtime.nproc, windows, out, opts, precision, resume, allow_other_data)
        return
    s = train(windows, out, cfg, resume=resume, given=set(opts), allow_other_data=allow_other_data, runtime=runtime)
    if not reports_errors():  # torchrun job: rank 0 reports
        return
    typer.echo(f"{s['out']}: {s['epochs_run']} epoch(s) run, now at epoch {s['epoch']}; best val ADE "
               f"{s['best_val_ade']:.4f} m at epoch {s['best_epoch']} (stop: {s['stop_reason']})")


def _launch(nproc: int, windows: Path, out: Path, opts: dict, precision: str, resume: bool,
            allow_other_data: bool) -> None:
    """``xtrack train`` in ``nproc`` processes (``pipeline.distributed.launch_train``); a failed job's exit."""
    from xtrack.pipeline.distributed import LaunchFailed, launch_train

    try:
        launch_train(nproc, windows, out, opts, precision, resume, allow_other_data)
    except LaunchFailed as e:
        if e.code == 2:  # bad input: rank 0 printed the line
            raise typer.Exit(code=2) from None
        fail(str(e), e.code)


@app.command("models")
@guarded
def models_cmd() -> None:
    """List every model of the catalogue: the presets with their architecture and training recipe (what
    `xtrack train` uses), the physics baselines and the shipped model (these predict without training)."""
    from dataclasses import asdict

    from xtrack.model import registry

    for name in registry.preset_names():
        r = ", ".join(f"{k}={v}" for k, v in asdict(registry.recipe(name)).items())
        mark = " (default)" if name == TrainConfig.model else ""
        typer.echo(f"{name}{mark}: arch {registry.preset(name).arch}; recipe {r}")
    typer.echo(f"physics baselines (no training): {', '.join(registry.names((registry.BASELINE,)))}")
    typer.echo(f"{registry.PRETRAINED} (no training): the shipped x-track-ctx trained on 5 h of simulated highway "
               f"(`xtrack predict {registry.PRETRAINED} WINDOWS`, `xtrack train WINDOWS --init {registry.PRETRAINED}`)")


@app.command("predict")
@guarded
def predict_cmd(
    source: Annotated[str, typer.Argument(help=f"run directory (uses best.pt), .pt checkpoint, {PRETRAINED!r} (the shipped "
                                         f"model) or baseline {' | '.join(PHYSICS_BASELINES)}")],
    windows: Annotated[Path, typer.Argument(help="windows.parquet")],
    out: Annotated[Path, typer.Option("--out", "-o", help="predictions.parquet to write")],
    split: Annotated[str, option(PredictConfig, "split")] = PredictConfig.split,
    name: Annotated[str | None, option(PredictConfig, "name")] = None,
    device: Annotated[str, option(PredictConfig, "device")] = PredictConfig.device,
) -> None:
    """Predict the future of every window of a split with a trained run or a physics baseline."""
    from xtrack.pipeline.predict import predict

    df = predict(windows, out, PredictConfig(source=source, split=split, name=name, device=device))
    typer.echo(f"{out}: {df.height} rows")


@app.command("evaluate")
@guarded
def evaluate_cmd(
    windows: Annotated[Path, typer.Argument(help="windows.parquet with the ground truth")],
    predictions: Annotated[list[Path] | None, typer.Argument(help="one or more predictions.parquet files")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="report directory")] = ...,
    protocol: Annotated[str | None, typer.Option(
        "--protocol", help="paper (the paper's tables) or cslstm (adds table L, the literature's: RMSE in m at "
        "1..5 s over every test sample, missing future steps masked, NLL per horizon; needs windows of `balance "
        f"--protocol cslstm`) ({' | '.join(PROTOCOLS)}; default: the windows' own protocol)")] = None,
    old_windows: Annotated[Path | None, typer.Option("--windows", hidden=True, help="deprecated: WINDOWS")] = None,
) -> None:
    """ADE, FDE and RMSE at 1..5 s (overall and per maneuver) and feasibility, one row per model."""
    from xtrack.pipeline.evaluate import evaluate

    if old_windows is not None:  # the old spelling: every argument is a predictions file
        windows, predictions = old_windows, [windows, *(predictions or [])]
        if windows in predictions:
            raise InputError("--windows", f"give the windows once: {windows} is WINDOWS already")
    if not predictions:
        raise InputError("PREDICTIONS", "missing: give one or more predictions.parquet files after WINDOWS")
    _, md = evaluate(predictions, windows, out, protocol=None if protocol is None else protocol.lower())
    if old_windows is not None:  # after the work: an error stays the one line on stderr
        deprecated("`evaluate PREDICTIONS... --windows WINDOWS`", "`xtrack evaluate WINDOWS PREDICTIONS...`")
    typer.echo(md)
