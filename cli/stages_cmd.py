"""``xtrack derive``, ``xtrack balance``, ``xtrack window``: thin wrappers over ``pipeline.derive``,
``pipeline.balance`` and ``pipeline.window`` (parse options, build the frozen config, call one function).

Like every command: the result (what was written) on stdout, progress and diagnostics on stderr."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.cli.options import option
from xtrack.pipeline.balance import BalanceConfig, balance, parse_ratio
from xtrack.pipeline.derive import DeriveConfig, derive
from xtrack.pipeline.io import num_rows
from xtrack.pipeline.window import WindowConfig, window

_DERIVE, _BAL, _WIN = DeriveConfig(), BalanceConfig(), WindowConfig()
_D, _B, _W = DeriveConfig, BalanceConfig, WindowConfig


def _ratio(values: tuple[float, ...]) -> str:
    return ":".join(f"{v:g}" for v in values)


Workers = Annotated[int, typer.Option("--workers", "-j", min=1, help="Processes over recordings (output order fixed).")]
Out = Annotated[Path, typer.Option("--out", "-o", help="Output Parquet file (written atomically).")]


@app.command("derive")
@guarded
def derive_cmd(
    tracks: Annotated[Path, typer.Argument(help="tracks.parquet from `xtrack ingest`.")],
    out: Out,
    window_s: Annotated[float | None, option(_D, "window_s", "--window-s")] = _DERIVE.window_s,
    polyorder: Annotated[int, option(_D, "polyorder", "--polyorder")] = _DERIVE.polyorder,
    standstill_mps: Annotated[float, option(_D, "standstill_mps", "--standstill-mps")] = _DERIVE.standstill_mps,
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
    seed: Annotated[int, option(_B, "seed", "--seed")] = _BAL.seed,
    stride_s: Annotated[float, option(_B, "stride_s", "--stride-s")] = _BAL.stride_s,
    history_s: Annotated[float, option(_B, "history_s", "--history-s")] = _BAL.history_s,
    future_s: Annotated[float, option(_B, "future_s", "--future-s")] = _BAL.future_s,
    segment_s: Annotated[float, option(_B, "segment_s", "--segment-s")] = _BAL.segment_s,
    ratio: Annotated[str, option(_B, "ratio", "--ratio")] = _ratio(_BAL.ratio),
    no_balance: Annotated[bool, typer.Option("--no-balance", help="Keep every candidate (no down-sampling).")] = False,
    split: Annotated[str, option(_B, "split", "--split")] = _ratio(_BAL.split),
    folds: Annotated[int, option(_B, "folds", "--folds")] = _BAL.folds,
    fold: Annotated[int, option(_B, "fold", "--fold")] = _BAL.fold,
    balance_train: Annotated[bool, option(_B, "balance_train", "--balance-train/--all-train")] = _BAL.balance_train,
    protocol: Annotated[str, option(_B, "protocol", "--protocol")] = _BAL.protocol,
    max_lane: Annotated[int, option(_B, "max_lane", "--max-lane")] = _BAL.max_lane,
    cslstm_split: Annotated[str, option(_B, "cslstm_split", "--cslstm-split")] = _BAL.cslstm_split,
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


@app.command("window")
@guarded
def window_cmd(
    derived: Annotated[Path, typer.Argument(help="derived.parquet from `xtrack derive`.")],
    scenarios: Annotated[Path, typer.Argument(help="scenarios.parquet from `xtrack balance`.")],
    out: Out,
    rate_hz: Annotated[float, option(_W, "rate_hz", "--rate-hz")] = _WIN.rate_hz,
    # a validated string, not an Enum: a bad value is then one "error: ..." line like every other input error
    neighbours: Annotated[str, option(_W, "neighbours", "--neighbours")] = _WIN.neighbours,
    workers: Workers = 1,
) -> None:
    """Cut model-ready fixed-size windows (local frame, 9 slots, social grid) for every scenario."""
    window(derived, scenarios, out, WindowConfig(rate_hz=rate_hz, neighbours=neighbours), workers=workers)
    typer.echo(f"{out}: {num_rows(out)} windows")
