"""One simulated recording: network + demand -> ``sumo`` -> FCD -> highD CSVs (or raw SUMO output).

:func:`run_sumo` simulates ``warmup_s + minutes * 60`` s at ``frame_rate_hz`` (``--step-length``) with
``--lateral-resolution`` so lane changes are continuous lateral motion, and writes FCD from ``warmup_s`` on
(``--device.fcd.begin``), only for vehicles touching a polygon around the observed section
(``--fcd-output.filter-shapes``): Parquet for the highD conversion, XML for ``--format sumo``.

Beside the CSVs goes ``NN_simulation.json``: the full :class:`SimConfig` and the SUMO version, so the
recording can be rebuilt byte for byte (``xtrack simulate --config NN_simulation.json``) and
``xtrack ingest --format highd`` carries the parameters into the tracks artifact.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from xtrack.pipeline import io
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.sumo import read_fcd
from xtrack.pipeline.io import atomic_path
from xtrack.pipeline.sim.config import VTYPES, SimConfig
from xtrack.pipeline.sim.convert import fcd_to_highd, highd_paths, prefix, readable, write_highd
from xtrack.pipeline.sim.network import FOV_SHAPE, build_network, write_observed_shape, write_routes
from xtrack.pipeline.sim.tools import (
    SumoTools,
    copy_without_header,
    find_sumo,
    run_tool,
    sumo_has_parquet,
    sumo_version,
)

FORMATS = ("highd", "sumo")
SIMULATION_SUFFIX = "_simulation.json"
#: ``format`` key of a simulation JSON (what ``--config`` accepts)
SIMULATION_FORMAT = "xtrack-simulation"


def run_sumo(cfg: SimConfig, tools: SumoTools, net: Path, routes: Path, fcd: Path) -> Path:
    """Simulate at ``cfg.frame_rate_hz`` and write FCD (``.parquet`` or ``.xml`` by suffix) for t >= warmup_s,
    only of vehicles touching the observed section (:func:`write_observed_shape`)."""
    shape = write_observed_shape(cfg, net.parent)
    run_tool(
        [str(tools.sumo), "-n", str(net), "-r", str(routes), "--begin", "0", "--end", f"{cfg.end_s:.2f}",
         "--step-length", f"{cfg.step_s}", "--lateral-resolution", f"{cfg.lateral_resolution_m}",
         "--seed", str(cfg.seed), "--fcd-output", str(fcd), "--fcd-output.acceleration",
         "--precision", "4", "-a", str(shape), "--fcd-output.filter-shapes", FOV_SHAPE,
         "--device.fcd.begin", f"{cfg.warmup_s:.2f}", "--no-step-log", "true",
         "--duration-log.disable", "true", "--no-warnings", "true", "--collision.action", "warn"],
        tools, net.parent,
    )  # fmt: skip
    return fcd


def sumo_paths(out_dir: Path, recording_id: int = 1, digits: int = 2) -> tuple[Path, Path, Path]:
    """``--format sumo`` outputs: ``NN_fcd.xml``, ``NN_vtypes.json`` (vehicle sizes), ``NN_road.net.xml``."""
    p = prefix(recording_id, digits)
    return out_dir / f"{p}fcd.xml", out_dir / f"{p}vtypes.json", out_dir / f"{p}road.net.xml"


def simulation_path(out_dir: Path, recording_id: int = 1, digits: int = 2) -> Path:
    """``NN_simulation.json``: the parameters of recording ``NN``."""
    return Path(out_dir) / f"{prefix(recording_id, digits)}{SIMULATION_SUFFIX[1:]}"


def output_paths(cfg: SimConfig, out_dir: Path, fmt: str = "highd", digits: int = 2) -> list[Path]:
    """Every file :func:`simulate` writes for ``cfg`` (checked for existence before any work)."""
    files = highd_paths if fmt == "highd" else sumo_paths
    return [
        *files(Path(out_dir), cfg.recording_id, digits),
        simulation_path(out_dir, cfg.recording_id, digits),
    ]


def vtypes_json() -> dict:
    """``{type id: {length, width, class}}`` (m; class as ``schema.VEHICLE_CLASSES``) for ``ingest --vtypes``."""
    return {t.id: {"length": t.length_m, "width": t.width_m, "class": t.highd_class.lower()} for t in VTYPES}


def simulation_record(cfg: SimConfig, tools: SumoTools) -> dict:
    """What ``NN_simulation.json`` holds: the config that rebuilds the recording and the SUMO that ran it."""
    return {"format": SIMULATION_FORMAT, "sumo": sumo_version(tools), "config": cfg.to_json()}


def read_simulation(path: Path) -> SimConfig:
    """The :class:`SimConfig` recorded in a ``NN_simulation.json`` (InputError naming the file otherwise)."""
    if not os.path.lexists(path):
        raise InputError(path, "not found")
    path = io.check_file(path)  # (a FIFO or a device would block: refused)
    if path.stat().st_size > 1 << 20:
        raise InputError(path, "is larger than 1 MiB: not an xtrack simulation record")
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "not found") from None
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable JSON file ({type(e).__name__})") from None
    if (
        not isinstance(d, dict)
        or d.get("format") != SIMULATION_FORMAT
        or not isinstance(d.get("config"), dict)
    ):
        raise InputError(path, f"not an xtrack simulation record (no format {SIMULATION_FORMAT!r} + config)")
    cfg = SimConfig.from_json(d["config"], path)
    cfg.validate(path)
    return cfg


def _write_json(path: Path, data: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        readable(tmp)


def _write_sumo(out_dir: Path, fcd: Path, net: Path, recording_id: int, digits: int) -> list[Path]:
    """``NN_fcd.xml`` (header stripped), ``NN_vtypes.json`` and ``NN_road.net.xml``, each atomically."""
    fcd_dest, vt_dest, net_dest = sumo_paths(out_dir, recording_id, digits)
    with atomic_path(fcd_dest) as tmp:
        copy_without_header(fcd, tmp)
        readable(tmp)
    _write_json(vt_dest, vtypes_json())
    with atomic_path(net_dest) as tmp:
        copy_without_header(net, tmp)
        readable(tmp)
    return [fcd_dest, vt_dest, net_dest]


#: the stage name in the output folder's manifest (``io.MANIFEST``)
MANIFEST_STAGE = "simulate"


def check_outputs(paths: list[Path]) -> None:
    """Refuse to start when an output exists that an earlier simulate did not write (the folder's
    ``io.MANIFEST`` lists what simulate wrote): simulate never replaces a file it did not write."""
    for p in paths:
        if p.is_dir() or p.is_symlink() or (p.exists() and not p.is_file()):
            raise InputError(p, "exists and is not a regular file; choose another --out folder")
        if p.exists():
            stage, own, _ = io.manifest_entries(p.parent)
            if stage != MANIFEST_STAGE or p.name not in own:
                raise InputError(p, "already exists and was not written by xtrack simulate; choose another "
                                    "--out folder or remove it")


def check_out_dir(out_dir: Path) -> Path:
    """The output folder: absent, empty, or one an earlier simulate wrote into (``io.check_output``)."""
    return io.check_output(Path(out_dir), MANIFEST_STAGE, "simulation folder", kind="dir")


def simulate(cfg: SimConfig, out_dir: str | Path, fmt: str = "highd", digits: int = 2,
             manifest: bool = True) -> list[Path]:
    """Run the whole simulation and write ``fmt`` to ``out_dir``; returns the written paths.

    'highd': ``NN_tracks.csv``, ``NN_tracksMeta.csv``, ``NN_recordingMeta.csv``; 'sumo': :func:`sumo_paths`
    (read back with ``xtrack ingest NN_fcd.xml --format sumo --vtypes NN_vtypes.json --net NN_road.net.xml``);
    both with ``NN_simulation.json`` (last). ``NN`` is ``cfg.recording_id`` with ``digits`` digits.

    Nothing is written to ``out_dir`` unless the simulation and conversion succeed; an existing output file
    that an earlier simulate did not write is an error before anything runs. ``manifest``: list the outputs
    in the folder's manifest (False when the caller does, e.g. the corpus build for all its recordings).
    """
    cfg.validate()
    if fmt not in FORMATS:
        raise InputError(None, f"--format must be highd or sumo, got {fmt!r}")
    tools = find_sumo()
    out_dir = check_out_dir(out_dir)
    check_outputs(output_paths(cfg, out_dir, fmt, digits))
    record = simulation_record(cfg, tools)
    names = [p.name for p in output_paths(cfg, out_dir, fmt, digits)]
    # listed before they are written; a failure before the first one leaves the folder as it was
    with io.manifest_first(out_dir, MANIFEST_STAGE, names) if manifest else contextlib.nullcontext():
        return _simulate(cfg, tools, record, out_dir, fmt, digits)


def _simulate(cfg: SimConfig, tools: SumoTools, record: dict, out_dir: Path, fmt: str, digits: int) -> list[Path]:
    # SUMO's work folder is tagged with the output: one left by a killed run goes with the next run's check
    with io.scratch_dir(out_dir, "sim") as work:
        net = build_network(cfg, tools, work)
        routes = write_routes(cfg, work)
        if fmt == "sumo":
            fcd = run_sumo(cfg, tools, net, routes, work / "fcd.xml")
            paths = _write_sumo(out_dir, fcd, net, cfg.recording_id, digits)
            _write_json(simulation_path(out_dir, cfg.recording_id, digits), record)
            return [*paths, simulation_path(out_dir, cfg.recording_id, digits)]
        # builds without Arrow write XML: ~5x larger and slower to parse, same rows
        fcd = work / ("fcd.parquet" if sumo_has_parquet(tools) else "fcd.xml")
        frame = read_fcd(run_sumo(cfg, tools, net, routes, fcd))
    tables = fcd_to_highd(frame, cfg)
    if tables[0].height == 0:
        raise InputError(None, "the simulation produced no vehicles in the observed section")
    paths = write_highd(out_dir, tables, cfg.recording_id, digits)
    _write_json(simulation_path(out_dir, cfg.recording_id, digits), record)
    return [*paths, simulation_path(out_dir, cfg.recording_id, digits)]
