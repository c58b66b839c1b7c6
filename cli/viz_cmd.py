"""``xtrack viz``: one Rerun recording (.rrd) of scenarios, predictions, attention and kinematic rollouts,
from artifacts only."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.cli.options import deprecated, option
from xtrack.viz.config import VizConfig


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _viewer() -> str | None:
    """The ``rerun`` executable next to this Python (the venv's), else on PATH."""
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.is_file() else shutil.which("rerun")


@app.command("viz")
@guarded
def viz(
    windows: Annotated[Path | None, typer.Argument(help="windows.parquet (from `xtrack window`); required")] = None,
    out: Annotated[Path, typer.Option("--out", "-o", help="the .rrd file to write")] = ...,
    predictions: Annotated[
        list[Path] | None, typer.Option("--predictions", help="predictions Parquet (repeatable, one per model); "
                                        "its attention sidecar <pred>.attention.parquet is read when present")
    ] = None,
    attention: Annotated[
        list[Path] | None, typer.Option("--attention", help="attention artifact from `xtrack predict` (repeatable), "
                                        "besides the sidecars found next to --predictions")
    ] = None,
    recording: Annotated[str | None, option(VizConfig, "recording", "--recording")] = None,
    scenarios: Annotated[int | None, option(VizConfig, "scenarios", "--scenarios", min=1,
                                            default=str(VizConfig.scenarios))] = None,
    per_vehicle: Annotated[int | None, option(VizConfig, "per_vehicle", "--per-vehicle", min=1,
                                              default=str(VizConfig.per_vehicle))] = None,
    tracks: Annotated[
        Path | None, typer.Option("--tracks", help="tracks/derived.parquet: draw every vehicle of the time span")
    ] = None,
    no_sidecars: Annotated[
        bool, typer.Option("--no-sidecars", help="do not read the attention sidecars beside --predictions")
    ] = False,
    spawn: Annotated[bool, typer.Option("--spawn", help="open the Rerun viewer when a display exists")] = False,
    old_windows: Annotated[Path | None, typer.Option("--windows", hidden=True, help="deprecated: WINDOWS")] = None,
) -> None:
    """Write ONE Rerun recording: road, vehicles, predicted vs true futures, attention, kinematic plots.

    Reads artifacts only. Shows N windows of one recording (--recording, default the first recording with
    predictions), preferring windows that have predictions or attention: one per vehicle (--per-vehicle),
    taken in turn from each maneuver class, so every class is present; each target gets a tab.
    """
    from dataclasses import replace

    from xtrack.pipeline.errors import InputError
    from xtrack.viz.recording import check_out, write_recording
    from xtrack.viz.scene import load_scene

    # WINDOWS is optional to typer only so that the old `--windows WINDOWS` still parses
    if old_windows is not None:
        if windows is not None:
            raise InputError("--windows", f"give the windows once: {windows} is WINDOWS already")
        windows = old_windows
    if windows is None:
        raise InputError("WINDOWS", "missing: give the windows.parquet to show (`xtrack viz WINDOWS --out OUT`)")
    check_out(out, inputs=[windows, *(predictions or []), *(attention or []), *([tracks] if tracks else [])])
    # Unset options keep VizConfig's own defaults (stated once there).
    given = {"scenarios": scenarios, "recording": recording, "per_vehicle": per_vehicle}
    cfg = replace(VizConfig(), sidecars=not no_sidecars, **{k: v for k, v in given.items() if v is not None})
    scene = load_scene(windows, list(predictions or []), attention=list(attention or []), tracks=tracks, cfg=cfg)
    counts = write_recording(scene, out)
    if old_windows is not None:  # after the work: an error stays the one line on stderr
        deprecated("`viz --windows WINDOWS`", "`xtrack viz WINDOWS`")
    typer.echo(
        f"{out}: {counts['windows']} scenario(s) of recording {scene.recording.recording_id}, "
        f"{counts['vehicles']} vehicles, models: {', '.join(counts['models']) or 'none'}"
        + (f", attention: {', '.join(counts['attention_models'])}" if counts["attention_targets"] else "")
    )
    exe = _viewer()
    if spawn and _has_display() and exe:
        subprocess.Popen([exe, str(out)], start_new_session=True)  # detached: the CLI returns at once
        print("opened the Rerun viewer", file=sys.stderr)
    elif spawn:
        print(f"no display (DISPLAY / WAYLAND_DISPLAY unset): open the recording with `rerun {out}`", file=sys.stderr)
