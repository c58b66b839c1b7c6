"""``xtrack export-mcap``: a tracks / derived Parquet (+ predictions) -> a Foxglove-readable mcap log.

The file layout is documented in ``pipeline.mcap_layout``; ``xtrack ingest --format mcap`` reads it back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.pipeline import schema as S
from xtrack.pipeline.io import read_parquet, recordings
from xtrack.pipeline.predictions import read_predictions


@app.command("export-mcap")
@guarded
def export_mcap_cmd(
    tracks: Annotated[
        Path, typer.Argument(help="tracks.parquet or derived.parquet (its metadata holds the recordings).")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .mcap file.")],
    predictions: Annotated[
        list[Path] | None,
        typer.Option(
            "--predictions", "-p", help="predictions.parquet to add as /predictions/<model> (repeatable)."
        ),
    ] = None,
) -> None:
    """Write TRACKS as an mcap log: /tracks/<recording> (exact data), /scene/<recording> and /predictions/<model>
    (foxglove.SceneUpdate, open in Foxglove's 3D panel). Round trip: ``xtrack ingest OUT --format mcap``."""
    from xtrack.pipeline.export.mcap import check_out, write_mcap

    check_out(out, inputs=[tracks, *(predictions or [])])
    df, meta = read_parquet(tracks, required=S.required_names(S.TRACKS), what="tracks table")
    df = S.conform(df, S.TRACKS)
    recs = recordings(meta)
    pred = read_predictions(predictions, "predictions table", one_file_per_model=False)[0] if predictions else None
    write_mcap(df, recs, out, predictions=pred, source=tracks)
    n_rec = df[S.RECORDING_ID].n_unique()
    n_pred = 0 if pred is None else pred.select(S.MODEL, S.RECORDING_ID, S.TRACK_ID, S.T0_FRAME).n_unique()
    typer.echo(f"{out}: {df.height} rows, {n_rec} recording(s), {n_pred} prediction(s)")
