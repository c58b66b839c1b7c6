"""``xtrack export-mat``: the literature's sample set -> CS-LSTM's ``TrainSet.mat`` / ``ValSet.mat`` /
``TestSet.mat`` (layout: ``pipeline.mat_layout``; the rules: ``pipeline.cslstm``).

Inputs: the tracks or derived table that ``balance --protocol cslstm`` read, and the scenarios it wrote. The
samples, their split, dataset and vehicle ids and maneuver labels are the scenarios'; every row's frame-of-
dataset coordinates, lanes and the social grid are computed again from the table with the same functions
(and checked against the scenarios), so the table must be the one the scenarios were made from (its content
hash is in their metadata).

Each file holds its split's samples (``traj``, rows ordered by dsId, vehicle id, frame) and, as
``preprocess_data.m`` builds them, the whole track of every vehicle of that split (``tracks``), including
vehicles without a sample; a grid cell may name a vehicle of another split, whose track that file then
lacks (the loaders skip such neighbours).
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.cslstm import (
    CARRIAGEWAY,
    LANE,
    NEEDED,
    SAMPLE,
    X_FT,
    Y_FT,
    Job,
    Steps,
    dataset_table,
    grid_cells,
    jobs_of,
    read_job,
)
from xtrack.pipeline.cslstm_split import row_splits, split_rules
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.mat_layout import (
    EXTRA_TRACKS,
    FILES,
    FORMAT,
    META,
    N_COLS,
    TRACKS,
    TRAJ,
    VEHICLES,
)
from xtrack.pipeline.mat_writer import Cells, MatWriter, iter_blocks
from xtrack.pipeline.runner import map_ordered

STAGE = "export-mat"
assert tuple(FILES) == schema.SPLITS  # a split index is an index into FILES
OUT_FILES = tuple(FILES.values())
_SCEN_COLS = [schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME, schema.SPLIT, schema.DS_ID, schema.VEH_ID,
              schema.LAT_MANEUVER, schema.LON_MANEUVER]
_CLASS_IDX = {c: i for i, c in enumerate(schema.VEHICLE_CLASSES)}


def _export_job(path: str, job: Job, recs: dict, st: Steps, max_lane: int, ds_of: dict[int, int],
                scen: pl.DataFrame, rules: dict) -> tuple[np.ndarray, np.ndarray, pl.DataFrame]:
    """(split index (n,) into ``FILES``, traj rows (n, 47) float32 ordered by split, dsId, vehicle id, frame;
    track rows: split, ds, veh, track_id, class, frame, X, Y, lane, length, width) of one dataset group."""
    df = read_job(path, job, [*NEEDED, schema.WIDTH_M, schema.VEHICLE_CLASS])
    t, _ = dataset_table(df, recs, st, max_lane, path)
    cw = t[CARRIAGEWAY].to_numpy()
    ds = np.array([ds_of.get(k, 0) for k in range(int(cw.max()) + 1)] if cw.size else [0], np.int64)[cw]
    track = t[schema.TRACK_ID].to_numpy()
    split = row_splits(t[schema.RECORDING_ID], track, recs, rules)
    keys = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME]
    j = (scen.rename({schema.T0_FRAME: schema.FRAME})
         .join(t.select(keys).with_row_index("_row"), on=keys, how="left"))
    if j["_row"].null_count():
        r = j.filter(pl.col("_row").is_null()).row(0, named=True)
        raise InputError(path, f"scenario of track {r[schema.TRACK_ID]} at frame {r[schema.FRAME]} in "
                               f"{r[schema.RECORDING_ID]} has no row in this table (not the table it was made from)")
    rows = j["_row"].to_numpy().astype(np.int64)
    veh = t[schema.VEH_ID].to_numpy()
    lat, lon = t[schema.LAT_MANEUVER].to_numpy(), t[schema.LON_MANEUVER].to_numpy()
    same = ((j[schema.DS_ID].to_numpy() == ds[rows]) & (j[schema.VEH_ID].to_numpy() == veh[rows])
            & (j[schema.LAT_MANEUVER].to_numpy() == lat[rows]) & (j[schema.LON_MANEUVER].to_numpy() == lon[rows])
            & (j[schema.SPLIT].replace_strict({n: i for i, n in enumerate(schema.SPLITS)}, return_dtype=pl.Int8)
               .to_numpy() == split[rows]) & t[SAMPLE].to_numpy()[rows])
    if not same.all():
        r = j.row(int(np.flatnonzero(~same)[0]), named=True)
        raise InputError(path, f"scenarios disagree with the table at track {r[schema.TRACK_ID]}, frame "
                               f"{r[schema.FRAME]} of {r[schema.RECORDING_ID]} (edited, or made with other settings)")
    frame, lane, y_ft = t[schema.FRAME].to_numpy(), t[LANE].to_numpy(), t[Y_FT].to_numpy()
    block = np.empty((rows.size, N_COLS), np.float32)
    for k in np.unique(cw):  # one dataset (carriageway) at a time: its rows make its grids
        sel = np.flatnonzero(cw == k)
        local = np.full(t.height, -1, np.int64)
        local[sel] = np.arange(sel.size)
        mine = np.flatnonzero(cw[rows] == k)
        block[mine, 8:] = grid_cells(frame[sel], lane[sel], y_ft[sel], veh[sel], local[rows[mine]])
    for c, v in enumerate((ds, veh, frame, t[X_FT].to_numpy(), y_ft, lane, lat, lon)):
        block[:, c] = v[rows]
    s_idx = split[rows].astype(np.int64)  # index into schema.SPLITS, the order of FILES
    order = np.lexsort((block[:, 2], block[:, 1], block[:, 0], s_idx))
    # the tracks of each split's vehicles, compact: per vehicle (ds, veh, track id, class, rows), per row
    # [frame, X, Y] and [lane, length, width] as float32, in (ds, veh, frame) order
    cls = t[schema.VEHICLE_CLASS].replace_strict(_CLASS_IDX, default=len(_CLASS_IDX) - 1, return_dtype=pl.Int64)
    geo_all = np.stack([frame.astype(np.float32), t[X_FT].to_numpy(), y_ft], 1)
    extra_all = t.select(pl.col(LANE).cast(pl.Float32), pl.col(schema.LENGTH_M).cast(pl.Float32),
                         pl.col(schema.WIDTH_M).cast(pl.Float32)).to_numpy()
    parts = []
    for i in range(len(FILES)):
        sel = np.flatnonzero(split == i)
        o = sel[np.lexsort((frame[sel], veh[sel], ds[sel]))]
        new = np.r_[True, (ds[o][1:] != ds[o][:-1]) | (veh[o][1:] != veh[o][:-1])] if o.size else np.zeros(0, bool)
        first = o[new]
        n_rows = np.diff(np.r_[np.flatnonzero(new), o.size])
        vehicles = np.stack([ds[first], veh[first], track[first], cls.to_numpy()[first], n_rows], 1).astype(np.int64)
        parts.append((vehicles.reshape(-1, 5), geo_all[o], extra_all[o]))
    return s_idx[order], block[order], parts


def _finish(w: MatWriter, region, split: str, parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
            meta: dict) -> dict:
    """After the streamed ``traj``: the split's ``tracks`` and xtrack's extras from every job's (vehicles,
    [frame, X, Y] rows, [lane, length, width] rows); returns its counts."""
    w.resume(region)
    vehicles = np.concatenate([v for v, _, _ in parts]) if parts else np.zeros((0, 5), np.int64)
    shape = (int(vehicles[:, 0].max()), int(vehicles[:, 1].max())) if vehicles.size else (0, 0)

    def cells(k: int) -> Cells:
        out = {}
        for v, *arrays in parts:
            ends = np.cumsum(v[:, 4])
            for (ds, veh, *_), a, b in zip(v, ends - v[:, 4], ends):
                out[(int(ds) - 1, int(veh) - 1)] = arrays[k][a:b]  # a view: (rows, 3) C order is the 3 x rows array's
        return Cells(shape, out)

    w.cells(TRACKS, cells(0))
    w.text(META, json.dumps({**meta, "split": split}, sort_keys=True))
    w.cells(EXTRA_TRACKS, cells(1))
    w.numeric_columns(VEHICLES, len(vehicles), iter_blocks([vehicles[:, :4].astype(np.float64)], 4), 4, np.float64)
    return {"samples": region.n_rows, "vehicles": len(vehicles), "datasets": int(np.unique(vehicles[:, 0]).size)}


def _sample_set(scenarios: Path, smeta: dict) -> tuple[dict, dict]:
    """(protocol, config) of a cslstm scenarios table's metadata, each field export-mat reads checked: the
    metadata is input (a file edited elsewhere may hold anything there), so a wrong one is one line."""
    proto = smeta.get("protocol")
    if smeta.get("stage") != "balance" or not isinstance(proto, dict) or proto.get("name") != schema.PROTOCOL_CSLSTM:
        raise InputError(scenarios, "not a cslstm sample set: make it with `xtrack balance TABLE --protocol cslstm`")
    cfg = smeta.get("config") or {}

    def number(v, lo: float, whole: bool = False) -> bool:
        return (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= lo
                and (not whole or v == int(v)) and abs(v) < 1 << 31)

    def dataset(d) -> bool:
        return (isinstance(d, dict) and number(d.get("ds_id"), 1, True) and number(d.get("carriageway"), 0, True)
                and isinstance(d.get("recordings"), list) and all(isinstance(r, str) for r in d["recordings"]))

    checks = (("protocol rate_hz", number(proto.get("rate_hz"), 1e-9)),
              ("protocol datasets", isinstance(proto.get("datasets"), list) and all(map(dataset, proto["datasets"]))),
              ("config history_s", number(cfg.get("history_s"), 1e-9)),
              ("config future_s", number(cfg.get("future_s"), 1e-9)),
              ("config max_lane", number(cfg.get("max_lane", 0), 0, True)),
              ("config split", isinstance(cfg.get("split"), list) and len(cfg["split"]) == 3
               and all(number(v, 0) for v in cfg["split"])))
    for what, ok in checks:
        if not ok:
            raise InputError(scenarios, f"its xtrack metadata {what} is missing or not what balance --protocol "
                                        "cslstm writes (damaged, or edited)")
    return proto, cfg


def export_mat(table: str | Path, scenarios: str | Path, out: str | Path, workers: int = 1) -> dict:
    """Write ``out``/{TrainSet,ValSet,TestSet}.mat from a cslstm sample set; returns {split: counts} and the
    loader arguments. ``out`` must be absent, empty or an earlier export (``io.MANIFEST``)."""
    table, scenarios, out = Path(table), Path(scenarios), Path(out)
    io.check_output(out, STAGE, "export folder", kind="dir", files=OUT_FILES, inputs=[table, scenarios])
    smeta = io.read_meta(scenarios)
    proto, cfg = _sample_set(scenarios, smeta)
    scen, _ = io.read_parquet(scenarios, required=_SCEN_COLS, what="cslstm scenarios table")
    if smeta.get("inputs", {}).get("derived") != io.hash_file(table):
        raise InputError(table, f"not the table {scenarios.name} was made from (content hash differs)")
    meta = io.read_meta(table)
    recs = meta.get("recordings") or {}
    io.check_columns(table, [*NEEDED, schema.WIDTH_M, schema.VEHICLE_CLASS], "tracks / derived table")
    st = Steps.at(float(proto["rate_hz"]), cfg["history_s"], cfg["future_s"], scenarios)
    jobs = jobs_of(recs, table)
    ds_by = {(tuple(d["recordings"]), d["carriageway"]): d["ds_id"] for d in proto["datasets"]}
    rules = split_rules(table, recs, tuple(cfg["split"]))
    scen = scen.select(_SCEN_COLS)
    args = []
    for job in jobs:
        ds_of = {k: v for (r, k), v in ds_by.items() if r == job.recordings}
        sel = pl.col(schema.RECORDING_ID).is_in(list(job.recordings))
        args.append((str(table), job, recs, st, int(cfg.get("max_lane", 0)), ds_of, scen.filter(sel), rules))
    file_meta = {"format": FORMAT, "rate_hz": st.rate_hz, "loader": st.loader_args(), "units": "ft",
                 "frame": "X lateral to the right of travel, Y along travel, front centre, per dataset (cos, sin "
                          "of the travel direction in the source frame)",
                 "datasets": proto["datasets"], "max_lane": int(cfg.get("max_lane", 0))}
    n_split = {s: scen.filter(pl.col(schema.SPLIT) == s).height for s in FILES}
    counts = {}
    # the manifest first (created with the folder), taken back with the folder when the export fails before
    # a file was renamed into place: exit 2 leaves nothing written
    with io.manifest_first(out, STAGE, OUT_FILES), contextlib.ExitStack() as stack:
        # the three files at once: each job's samples go straight to their rows of each file's traj (column-major,
        # so a job's block is one run per column); only the tracks (3 numbers per row) wait for the end
        writers, regions, rows_done = {}, {}, dict.fromkeys(FILES, 0)
        for s, name in FILES.items():
            tmp = stack.enter_context(io.atomic_path(out / name))
            writers[s] = MatWriter(stack.enter_context(open(tmp, "wb")))
            regions[s] = writers[s].reserve_columns(TRAJ, n_split[s], N_COLS)
        tracks: dict[str, list] = {s: [] for s in FILES}
        for s_idx, block, parts in map_ordered(_export_job, args, workers, "export-mat", owner=out):
            bounds = np.searchsorted(s_idx, np.arange(len(FILES) + 1))
            for i, s in enumerate(FILES):
                regions[s].write_rows(rows_done[s], block[bounds[i]:bounds[i + 1]])
                rows_done[s] += int(bounds[i + 1] - bounds[i])
                tracks[s].append(parts[i])
        for s in FILES:
            if rows_done[s] != n_split[s]:
                raise AssertionError(f"{s}: {rows_done[s]} traj rows written, {n_split[s]} scenarios")
            counts[s] = _finish(writers[s], regions[s], s, tracks[s], file_meta)
            tracks[s] = []
    files = ", ".join(f"{FILES[s]} {c['samples']} samples / {c['vehicles']} vehicles" for s, c in counts.items())
    print(f"export-mat: {files} -> {out}; read with ngsimDataset(path, t_h={st.history}, t_f={st.future}, "
          f"d_s={st.step})")
    return {"counts": counts, "loader": st.loader_args()}
