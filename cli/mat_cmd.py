"""``xtrack export-mat``: the literature's sample set -> CS-LSTM's .mat files (``pipeline.export.mat``).

``xtrack ingest --format cslstm-mat`` reads them back (``pipeline.ingest.cslstm_mat``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded


@app.command("export-mat")
@guarded
def export_mat_cmd(
    table: Annotated[Path, typer.Argument(help="tracks.parquet or derived.parquet: the table `balance --protocol "
                                               "cslstm` read.")],
    scenarios: Annotated[Path, typer.Argument(help="scenarios.parquet from `xtrack balance --protocol cslstm`.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder for TrainSet.mat, ValSet.mat, TestSet.mat.")],
    workers: Annotated[int, typer.Option("--workers", "-j", min=1, help="Processes over recordings.")] = 1,
) -> None:
    """Write the literature's sample set as CS-LSTM's .mat files (traj + tracks, feet; read by the CS-LSTM,
    STDAN, WSiP, BAT and HLTP loaders). Round trip: ``xtrack ingest OUT --format cslstm-mat``."""
    from xtrack.pipeline.export.mat import export_mat

    export_mat(table, scenarios, out, workers=workers)
