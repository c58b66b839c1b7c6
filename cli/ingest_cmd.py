"""``xtrack ingest``: source files of one format -> canonical tracks.parquet (``pipeline.ingest``).

``cli/mcap_cmd.py`` adds ``export-mcap`` beside it; this module only registers ``ingest``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.pipeline.ingest import FORMATS

_FORMAT_HELP = "Source format (one line each above)."


@app.command("ingest")
@guarded
def ingest_cmd(
    sources: Annotated[
        list[Path], typer.Argument(help="Input file(s), recording prefix(es) or directories.")
    ],
    # a validated string, not an Enum: an unknown format is then one "error: ..." line like every other input error
    fmt: Annotated[
        str, typer.Option("--format", "-f", help=_FORMAT_HELP, metavar="{" + ",".join(FORMATS) + "}")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output tracks.parquet.")],
    workers: Annotated[
        int, typer.Option("--workers", "-j", min=1, help="Processes reading recordings in parallel.")
    ] = 1,
    location: Annotated[
        str | None,
        typer.Option("--location", help="NGSIM combined CSV: keep only this Location (e.g. us-101)."),
    ] = None,
    vtypes: Annotated[
        Path | None,
        typer.Option(
            "--vtypes",
            help="SUMO: vType lengths from a .rou.xml / additional file, or a JSON {type: {length, width, class}}.",
        ),
    ] = None,
    net: Annotated[
        Path | None, typer.Option("--net", help="SUMO: .net.xml for lane directions and geometry.")
    ] = None,
) -> None:
    """Read SOURCE... of one format into one canonical tracks Parquet (one row per recording, track, frame).

    highd: NN_tracks.csv with NN_tracksMeta.csv and NN_recordingMeta.csv beside it, a prefix (data/01) or a directory.

    ngsim: the combined CSV with a header (pick a Location with --location) or 18-column trajectories-*.txt files.

    commonroad: CommonRoad 2018b XML scenario files or a directory of them.

    sumo: SUMO FCD output (--fcd-output .xml or .parquet); vehicle sizes from --vtypes, lane directions from --net.

    mcap: mcap logs written by xtrack export-mcap.

    cslstm-mat: CS-LSTM's TrainSet.mat / ValSet.mat / TestSet.mat (preprocess_data.m's or xtrack export-mat's), or
    a directory of them; one recording per file and dsId, the file's split kept.
    """
    from xtrack.pipeline.ingest import ingest

    fmt = fmt.lower()
    stats = ingest(sources, fmt, out, workers=workers, location=location, vtypes=vtypes, net=net)
    typer.echo(f"{out}: {stats['rows']} rows, {stats['tracks']} tracks, {stats['recordings']} recording(s) ({fmt})")
