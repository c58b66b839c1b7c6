"""``xtrack simulate``: SUMO highways written as highD-format recordings (or raw SUMO FCD XML)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from xtrack.cli.app import app, guarded
from xtrack.cli.options import option
from xtrack.pipeline.sim.config import SimConfig, check_options
from xtrack.pipeline.sim.corpus import CorpusConfig


@app.command("simulate")
@guarded
def simulate_cmd(
    out: Annotated[Path, typer.Option("--out", "-o", help="output folder (created if missing)")],
    minutes: Annotated[float | None, option(
        SimConfig, "minutes", default=f"{SimConfig.minutes:g}; {CorpusConfig.minutes:g} with --hours")] = None,
    seed: Annotated[int | None, option(SimConfig, "seed", default=f"{SimConfig.seed}")] = None,
    lanes: Annotated[int | None, option(SimConfig, "lanes", help="lanes per carriageway (one recording)",
                                        default=f"{SimConfig.lanes}")] = None,
    frame_rate: Annotated[int | None, option(
        SimConfig, "frame_rate_hz", "--frame-rate",
        default=f"{SimConfig.frame_rate_hz}; {CorpusConfig.frame_rate_hz} with --hours")] = None,
    hours: Annotated[
        float | None,
        typer.Option(
            help="a varied corpus: this many hours, one recording per seed, parameters drawn per seed"
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers", "-j", min=1,
            help=f"recordings simulated in parallel with --hours (default {CorpusConfig.workers})"
        ),
    ] = None,
    corpus_spec: Annotated[
        str | None,
        typer.Option("--corpus", help="with --hours: the draws (v1: the shipped model's corpus, the default; "
                     "v2: the candidate calibrated on US-101's regime)"),
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="rebuild a recording from its NN_simulation.json")
    ] = None,
    fmt: Annotated[
        str, typer.Option("--format", help="highd: NN_tracks/tracksMeta/recordingMeta.csv; sumo: NN_fcd.xml")
    ] = "highd",
) -> None:
    """Simulate a two-carriageway highway in SUMO (sublane model) and record it like highD.

    One recording by default (a straight road, free flow); --hours H builds a corpus of recordings whose
    demand, speed limit, lanes, ramps and driver parameters are drawn per seed (README: simulated corpus);
    --config rebuilds one recording byte for byte from the NN_simulation.json written beside it.
    """
    # lazy imports keep `xtrack --help` fast
    from xtrack.pipeline.sim import read_simulation, simulate

    check_options({"--minutes": minutes, "--seed": seed, "--lanes": lanes, "--frame-rate": frame_rate,
                   "--hours": hours, "--workers": workers, "--corpus": corpus_spec},
                  config=config, hours=hours, fmt=fmt)  # fmt: skip
    if config is not None:
        paths = simulate(read_simulation(config), out, fmt=fmt)
    elif hours is not None:
        from xtrack.pipeline.sim.corpus import simulate_corpus

        corpus = CorpusConfig(
            hours=hours,
            **{k: v for k, v in {"minutes": minutes, "seed": seed, "workers": workers,
                                 "frame_rate_hz": frame_rate, "spec": corpus_spec}.items() if v is not None},
        )  # fmt: skip
        t = time.perf_counter()
        paths = simulate_corpus(corpus, out)
        wall = time.perf_counter() - t
        typer.echo(
            f"simulate: {corpus.recordings} recordings x {corpus.minutes:g} min (seeds {corpus.seed}.."
            f"{corpus.seed + corpus.recordings - 1}) -> {out} in {wall:.0f} s "
            f"({corpus.recordings * corpus.minutes / (wall / 60):.1f} simulated min per wall min)"
        )
        return
    else:
        cfg = SimConfig(
            **{k: v for k, v in {"minutes": minutes, "seed": seed, "lanes": lanes,
                                 "frame_rate_hz": frame_rate}.items() if v is not None}
        )  # fmt: skip
        paths = simulate(cfg, out, fmt=fmt)
    for p in paths:
        typer.echo(str(p))
