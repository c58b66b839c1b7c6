"""``xtrack derive``, ``xtrack balance``, ``xtrack window``: thin wrappers over ``pipeline.derive``,
``pipeline.balance`` and ``pipeline.window`` (parse options, build the frozen config, call one function).

Like every command: the result (what was written) on stdout, progress and diagnostics on stderr."""

from __future__ import annotations

from dataclasses import replace
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.pipeline.balance import BalanceConfig, balance, parse_ratio
from xtrack.pipeline.derive import DeriveConfig, derive
from xtrack.pipeline.io import num_rows
from xtrack.pipeline.window import WindowConfig, window

_DERIVE, _BAL, _WIN = DeriveConfig(), BalanceConfig(), WindowConfig()


def _ratio(values: tuple[float, ...]) -> str:
    return ":".join(f"{v:g}" for v in values)


Workers = Annotated[int, typer.Option("--workers", "-j", min=1, help="Processes over recordings (output order fixed).")]
Out = Annotated[Path, typer.Option("--out", "-o", help="Output Parquet file (written atomically).")]


@app.command("derive")
@guarded
def derive_cmd(
    tracks: Annotated[Path, typer.Argument(help="tracks.parquet from `xtrack ingest`.")],
    out: Out,
    window_s: Annotated[float | None, typer.Option(
        "--window-s", help="Savitzky-Golay window, seconds (default: chosen per source rate so that 5 cm of "
        "position noise gives at most 0.3 m/s^2 of acceleration noise)")] = _DERIVE.window_s,
    polyorder: Annotated[int, typer.Option("--polyorder", help="Savitzky-Golay polynomial order (2 or 3).")] = _DERIVE.polyorder,
    standstill_mps: Annotated[
        float, typer.Option("--standstill-mps", help="Below this speed the heading is held and yaw rate is 0.")
    ] = _DERIVE.standstill_mps,
    workers: Workers = 1,
) -> None:
    """Smooth positions per track segment (Savitzky-Golay) and add speed, heading, a_lon, yaw rate."""
    report = derive(tracks, out, replace(_DERIVE, window_s=window_s, polyorder=polyorder,
                                         standstill_mps=standstill_mps), workers=workers)
    typer.echo(f"{out}: {report['total']['rows']} rows, {report['total']['segments']} track segments")


@app.command("balance")
@guarded
def balance_cmd(
    derived: Annotated[Path, typer.Argument(help="derived.parquet from `xtrack derive`.")],
    out: Out,
    seed: Annotated[int, typer.Option("--seed", help="Seed for the group shuffle and down-sampling.")] = _BAL.seed,
    stride_s: Annotated[float, typer.Option("--stride-s", help="Anchor spacing, seconds.")] = _BAL.stride_s,
    history_s: Annotated[float, typer.Option("--history-s", help="Observed history, seconds.")] = _BAL.history_s,
    future_s: Annotated[float, typer.Option("--future-s", help="Prediction horizon, seconds.")] = _BAL.future_s,
    segment_s: Annotated[
        float, typer.Option("--segment-s", help="Time-segment length for split groups (no split_group).")
    ] = _BAL.segment_s,
    ratio: Annotated[
        str, typer.Option("--ratio", help="Class ratio keep_lane:lane_change_left:lane_change_right.")
    ] = _ratio(_BAL.ratio),
    no_balance: Annotated[bool, typer.Option("--no-balance", help="Keep every candidate (no down-sampling).")] = False,
    split: Annotated[str, typer.Option("--split", help="train:val:test shares.")] = _ratio(_BAL.split),
    folds: Annotated[int, typer.Option("--folds", help="Grouped N-fold cross-validation instead of --split (0: off).")] = _BAL.folds,
    fold: Annotated[int, typer.Option("--fold", help="With --folds: this fold is test, the next one val.")] = _BAL.fold,
    balance_train: Annotated[bool, typer.Option("--balance-train/--all-train",
                                                help="Balance the train split too (paper) or keep every train candidate.")] = _BAL.balance_train,
    protocol: Annotated[str, typer.Option(
        "--protocol", help="Sample set: paper (balanced anchors, the options above) or cslstm (the literature's: "
        "every frame with 3 s of history of every vehicle, split 70:10:20 by vehicle id (--split), CS-LSTM's "
        "maneuver labels; for export-mat and evaluate --protocol cslstm).")] = _BAL.protocol,
    max_lane: Annotated[int, typer.Option(
        "--max-lane", help="cslstm: count lanes beyond this one as it (6 for NGSIM US-101, as preprocess_data.m; "
        "0: off).")] = _BAL.max_lane,
    cslstm_split: Annotated[str, typer.Option(
        "--cslstm-split", help="cslstm: split by vehicle id (vehicle, the literature's) or by whole split groups "
        "(groups: each sample where the paper protocol of the same --seed / --split / --folds / --fold puts its "
        "map segment, so models trained on these samples can be scored on the paper's windows).")] = _BAL.cslstm_split,
    workers: Workers = 1,
) -> None:
    """Label anchors (keep lane / lane change left / right), split leak-free by group, balance classes; or,
    with --protocol cslstm, the literature's every-sample set."""
    cfg = BalanceConfig(
        seed=seed, stride_s=stride_s, history_s=history_s, future_s=future_s, segment_s=segment_s,
        ratio=parse_ratio(ratio, "--ratio"), balance=not no_balance, split=parse_ratio(split, "--split"),
        folds=folds, fold=fold, balance_train=balance_train, protocol=protocol.lower(), max_lane=max_lane,
        cslstm_split=cslstm_split.lower(),
    )
    counts = balance(derived, out, cfg, workers=workers)["counts"]
    per_split = ", ".join(f"{s} {sum(counts[s].values())}" for s in counts)
    typer.echo(f"{out}: {sum(sum(c.values()) for c in counts.values())} scenarios ({per_split})")


class Neighbours(str, Enum):
    ghost = "ghost"
    mask = "mask"


@app.command("window")
@guarded
def window_cmd(
    derived: Annotated[Path, typer.Argument(help="derived.parquet from `xtrack derive`.")],
    scenarios: Annotated[Path, typer.Argument(help="scenarios.parquet from `xtrack balance`.")],
    out: Out,
    rate_hz: Annotated[float, typer.Option("--rate-hz", help="Model sample rate (divides the source rate).")] = _WIN.rate_hz,
    neighbours: Annotated[
        Neighbours, typer.Option("--neighbours", help="Missing neighbour slots: ghost (copy target) or mask.")
    ] = Neighbours(_WIN.neighbours),
    workers: Workers = 1,
) -> None:
    """Cut model-ready fixed-size windows (local frame, 9 slots, social grid) for every scenario."""
    window(derived, scenarios, out, WindowConfig(rate_hz=rate_hz, neighbours=neighbours.value), workers=workers)
    typer.echo(f"{out}: {num_rows(out)} windows")
