"""Commands ``train``, ``predict`` and ``evaluate`` (thin: parse options, build a config, call the stage)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, fail, guarded
from xtrack.model.constants import PHYSICS_BASELINES, PRETRAINED
from xtrack.pipeline.errors import reports_errors
from xtrack.pipeline.train_config import PRECISIONS, TrainConfig, TrainRuntime

RECIPE = "default: the preset's recipe, see `xtrack models`"


@app.command("train")
@guarded
def train_cmd(
    windows: Annotated[Path, typer.Argument(help="windows.parquet from the window stage")],
    out: Annotated[Path, typer.Option("--out", "-o", help="run directory, e.g. runs/NAME")],
    model: Annotated[str | None, typer.Option("--model", help=f"model preset (default {TrainConfig.model})")] = None,
    init: Annotated[str | None, typer.Option(
        "--init", help="start from this run directory, .pt checkpoint or 'pretrained' (the shipped model; "
                       f"fine-tune), or 'none' (random start) ({RECIPE})")] = None,
    modes: Annotated[int | None, typer.Option(
        help="train a multi-modal variant with K modes, each through the kinematic layer, e.g. --modes 6 "
             "(kinematic presets; default: the preset's, 1 for the paper's)")] = None,
    mode_kind: Annotated[str | None, typer.Option(
        help="free (learned modes, winner-takes-all) | maneuver (keep/left/right x hold/brake, needs "
             "--modes 6) (default: free)")] = None,
    epochs: Annotated[int | None, typer.Option(help=f"total epochs ({RECIPE})")] = None,
    batch_size: Annotated[int | None, typer.Option(help=f"windows per step ({RECIPE})")] = None,
    lr: Annotated[float | None, typer.Option(help=f"peak learning rate ({RECIPE})")] = None,
    optimizer: Annotated[str | None, typer.Option(help=f"adam | adamw ({RECIPE})")] = None,
    weight_decay: Annotated[float | None, typer.Option(help=f"weight decay ({RECIPE})")] = None,
    grad_clip: Annotated[float | None, typer.Option(help=f"max gradient norm, 0 = off ({RECIPE})")] = None,
    schedule: Annotated[str | None, typer.Option(help=f"constant | cosine | exponential learning rate ({RECIPE})")] = None,
    warmup_frac: Annotated[float | None, typer.Option(help=f"share of steps of linear warm-up ({RECIPE})")] = None,
    mirror_p: Annotated[float | None, typer.Option(
        help=f"probability of mirroring a training window left<->right ({RECIPE})")] = None,
    sampling: Annotated[str | None, typer.Option(
        help=f"uniform | balanced (maneuver classes equally likely) ({RECIPE})")] = None,
    patience: Annotated[int | None, typer.Option(help=f"early-stopping patience in epochs ({RECIPE})")] = None,
    min_val_windows: Annotated[int | None, typer.Option(
        help=f"with fewer validation windows, train all epochs and keep the last ({RECIPE})")] = None,
    min_epoch_steps: Annotated[int | None, typer.Option(
        help=f"optimiser steps an epoch has at least: a small train split is passed over several times per "
             f"epoch; 0 = one pass ({RECIPE})")] = None,
    epoch_steps: Annotated[int | None, typer.Option(
        help=f"optimiser steps of every epoch, whatever the train split's size (the budget is epochs x "
             f"epoch-steps updates); 0 = an epoch is a pass ({RECIPE})")] = None,
    lr_decay: Annotated[float | None, typer.Option(
        help=f"learning-rate factor per epoch of --schedule exponential ({RECIPE})")] = None,
    ema_epochs: Annotated[float | None, typer.Option(
        help=f"horizon of the weight average used for validation and best.pt, epochs; 0 = off ({RECIPE})")] = None,
    seed: Annotated[int | None, typer.Option(help=f"random seed (default {TrainConfig.seed})")] = None,
    device: Annotated[str | None, typer.Option(help=f"auto | cpu | cuda (default {TrainConfig.device})")] = None,
    max_minutes: Annotated[float | None, typer.Option(
        help="wall-clock safety net: stop cleanly at a mini-batch boundary after this many minutes, say so and "
             "record it in train_config.json (the result then depends on the machine's speed; --epochs does not)")] = None,
    precision: Annotated[str, typer.Option(
        help=f"{' | '.join(PRECISIONS)}: bf16 runs the forward pass under bfloat16 autocast")] = TrainRuntime.precision,
    nproc: Annotated[int, typer.Option(
        help="data-parallel processes on this node, started by torchrun (several nodes: run torchrun "
             "yourself, see the README)")] = TrainRuntime.nproc,
    resume: Annotated[bool, typer.Option("--resume", help="continue the run in --out from last.pt")] = False,
    allow_other_data: Annotated[bool, typer.Option(
        "--allow-other-data", help="with --resume: continue on another windows file than the run's")] = False,
) -> None:
    """Train a model on the train split; early stopping on validation ADE; best.pt / last.pt in --out."""
    from dataclasses import replace

    from xtrack.pipeline.train import train

    given_vals = {"model": model, "init": init, "modes": modes, "mode_kind": mode_kind, "epochs": epochs, "batch_size": batch_size, "lr": lr,
                  "optimizer": optimizer, "weight_decay": weight_decay, "grad_clip": grad_clip,
                  "schedule": schedule, "warmup_frac": warmup_frac, "mirror_p": mirror_p, "sampling": sampling,
                  "seed": seed, "device": device, "patience": patience, "max_minutes": max_minutes,
                  "ema_epochs": ema_epochs, "min_val_windows": min_val_windows,
                  "min_epoch_steps": min_epoch_steps, "epoch_steps": epoch_steps, "lr_decay": lr_decay}
    given = {k for k, v in given_vals.items() if v is not None}
    # Unset options keep TrainConfig's own defaults (one place); ``given`` tells --resume what the user set.
    cfg = replace(TrainConfig(), **{k: given_vals[k] for k in given})
    runtime = TrainRuntime(precision=precision, nproc=nproc).validate()
    if runtime.nproc > 1:
        _launch(runtime.nproc, windows, out, {k: given_vals[k] for k in given}, precision, resume, allow_other_data)
        return
    s = train(windows, out, cfg, resume=resume, given=given, allow_other_data=allow_other_data, runtime=runtime)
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
    split: Annotated[str, typer.Option(help="train | val | test | all")] = "test",
    name: Annotated[str | None, typer.Option(help="model name in the output (default: run / baseline)")] = None,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda")] = "cpu",
) -> None:
    """Predict the future of every window of a split with a trained run or a physics baseline."""
    from xtrack.pipeline.predict import PredictConfig, predict

    df = predict(windows, out, PredictConfig(source=source, split=split, name=name, device=device))
    typer.echo(f"{out}: {df.height} rows")


@app.command("evaluate")
@guarded
def evaluate_cmd(
    predictions: Annotated[list[Path], typer.Argument(help="one or more predictions.parquet files")],
    windows: Annotated[Path, typer.Option("--windows", help="windows.parquet with the ground truth")],
    out: Annotated[Path, typer.Option("--out", "-o", help="report directory")],
    protocol: Annotated[str | None, typer.Option(
        "--protocol", help="paper (the paper's tables) or cslstm (adds table L, the literature's: RMSE in m at "
        "1..5 s over every test sample, missing future steps masked, NLL per horizon; needs windows of `balance "
        "--protocol cslstm`) (default: the windows' own protocol)")] = None,
) -> None:
    """ADE, FDE and RMSE at 1..5 s (overall and per maneuver) and feasibility, one row per model."""
    from xtrack.pipeline.evaluate import evaluate

    _, md = evaluate(predictions, windows, out, protocol=None if protocol is None else protocol.lower())
    typer.echo(md)
