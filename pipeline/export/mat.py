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

import json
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
    track_splits,
)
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
    Cells,
    MatWriter,
    iter_blocks,
)
from xtrack.pipeline.runner import map_ordered

STAGE = "export-mat"
OUT_FILES = tuple(FILES.values())
_SCEN_COLS = [schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME, schema.SPLIT, schema.DS_ID, schema.VEH_ID,
              schema.LAT_MANEUVER, schema.LON_MANEUVER]
_CLASS_IDX = {c: i for i, c in enumerate(schema.VEHICLE_CLASSES)}
_DS = "_ds"


def _export_job(path: str, job: Job, recs: dict, st: Steps, max_lane: int, ds_of: dict[int, int],
                scen: pl.DataFrame, splits: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(traj rows: split + 47 float32 columns "c0".."c46"; track rows: split, ds, veh, track_id, class, frame,
    X, Y, lane, length, width) of one dataset group."""
    df = read_job(path, job, [*NEEDED, schema.WIDTH_M, schema.VEHICLE_CLASS])
    t = dataset_table(df, recs, st, max_lane, path)
    t = t.with_columns(pl.col(CARRIAGEWAY).replace_strict(ds_of, return_dtype=pl.Int64).alias(_DS))
    t = t.join(splits, on=[schema.RECORDING_ID, schema.TRACK_ID], how="left").with_row_index("_row")
    s = scen.rename({schema.T0_FRAME: schema.FRAME, schema.SPLIT: "_scen_split"})
    j = s.join(t, on=[schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME], how="left", suffix="_t")
    if j["_row"].null_count():
        r = j.filter(pl.col("_row").is_null()).row(0, named=True)
        raise InputError(path, f"scenario of track {r[schema.TRACK_ID]} at frame {r[schema.FRAME]} in "
                               f"{r[schema.RECORDING_ID]} has no row in this table (not the table it was made from)")
    same = ((pl.col(schema.DS_ID) == pl.col(_DS)) & (pl.col(schema.VEH_ID) == pl.col(f"{schema.VEH_ID}_t"))
            & (pl.col(schema.LAT_MANEUVER) == pl.col(f"{schema.LAT_MANEUVER}_t"))
            & (pl.col(schema.LON_MANEUVER) == pl.col(f"{schema.LON_MANEUVER}_t"))
            & (pl.col("_scen_split") == pl.col(schema.SPLIT)) & pl.col(SAMPLE))
    if not j.select(same.all()).item():
        r = j.filter(~same).row(0, named=True)
        raise InputError(path, f"scenarios disagree with the table at track {r[schema.TRACK_ID]}, frame "
                               f"{r[schema.FRAME]} of {r[schema.RECORDING_ID]} (edited, or made with other settings)")
    rows = j["_row"].to_numpy().astype(np.int64)
    n = t.height
    frame = t[schema.FRAME].to_numpy()
    lane = t[LANE].to_numpy()
    y_ft = t[Y_FT].to_numpy()
    veh = t[schema.VEH_ID].to_numpy()
    cw = t[CARRIAGEWAY].to_numpy()
    grid = np.zeros((rows.size, 39), np.int64)
    for k in np.unique(cw):
        sel = np.flatnonzero(cw == k)  # one dataset: rows of this carriageway
        local = np.full(n, -1, np.int64)
        local[sel] = np.arange(sel.size)
        mine = np.flatnonzero(cw[rows] == k)
        grid[mine] = grid_cells(frame[sel], lane[sel], y_ft[sel], veh[sel], local[rows[mine]])
    cols = [t[_DS].to_numpy()[rows], veh[rows], frame[rows], t[X_FT].to_numpy()[rows], y_ft[rows], lane[rows],
            t[schema.LAT_MANEUVER].to_numpy()[rows], t[schema.LON_MANEUVER].to_numpy()[rows]]
    block = np.empty((rows.size, N_COLS), np.float32)
    for c, v in enumerate(cols):
        block[:, c] = v
    block[:, 8:] = grid
    traj = pl.DataFrame({f"c{c}": block[:, c] for c in range(N_COLS)}).with_columns(
        t[schema.SPLIT].gather(rows))
    traj = traj.sort(schema.SPLIT, "c0", "c1", "c2")
    tracks = t.select(
        schema.SPLIT, pl.col(_DS), pl.col(schema.VEH_ID), schema.TRACK_ID,
        pl.col(schema.VEHICLE_CLASS).replace_strict(_CLASS_IDX, default=len(_CLASS_IDX) - 1, return_dtype=pl.Int64),
        schema.FRAME, X_FT, Y_FT, LANE, schema.LENGTH_M, schema.WIDTH_M,
    ).sort(schema.SPLIT, _DS, schema.VEH_ID, schema.FRAME)
    return traj, tracks


def _write_split(tmp: Path, split: str, traj: list[np.ndarray], tracks: pl.DataFrame, meta: dict) -> dict:
    """One .mat; returns its counts."""
    n = sum(b.shape[0] for b in traj)
    ds = tracks[_DS].to_numpy()
    veh = tracks[schema.VEH_ID].to_numpy()
    shape = (int(ds.max()), int(veh.max())) if tracks.height else (0, 0)
    key = np.stack([ds, veh], 1)
    starts = np.flatnonzero(np.r_[True, (np.diff(key, axis=0) != 0).any(1)]) if tracks.height else np.zeros(0, int)
    ends = np.r_[starts[1:], tracks.height]
    geo = tracks.select(pl.col(schema.FRAME).cast(pl.Float32), X_FT, Y_FT).to_numpy()  # (R, 3) float32
    extra = tracks.select(pl.col(LANE).cast(pl.Float64), schema.LENGTH_M, schema.WIDTH_M).to_numpy()
    cells = {(int(ds[a]) - 1, int(veh[a]) - 1): geo[a:b] for a, b in zip(starts, ends)}
    extra_cells = {(int(ds[a]) - 1, int(veh[a]) - 1): extra[a:b] for a, b in zip(starts, ends)}
    vehicles = tracks.select(pl.col(_DS), schema.VEH_ID, schema.TRACK_ID, schema.VEHICLE_CLASS).to_numpy()[starts]
    with open(tmp, "wb") as f:
        w = MatWriter(f)
        w.numeric_columns(TRAJ, n, iter_blocks(traj, N_COLS), N_COLS)
        w.cells(TRACKS, Cells(shape, cells))
        w.text(META, json.dumps({**meta, "split": split}, sort_keys=True))
        w.cells(EXTRA_TRACKS, Cells(shape, extra_cells))
        w.numeric_columns(VEHICLES, len(starts), iter_blocks([vehicles.astype(np.float64)], 4), 4, np.float64)
    return {"samples": n, "vehicles": len(starts), "datasets": int(np.unique(ds).size)}


def export_mat(table: str | Path, scenarios: str | Path, out: str | Path, workers: int = 1) -> dict:
    """Write ``out``/{TrainSet,ValSet,TestSet}.mat from a cslstm sample set; returns {split: counts} and the
    loader arguments. ``out`` must be absent, empty or an earlier export (``io.MANIFEST``)."""
    table, scenarios, out = Path(table), Path(scenarios), Path(out)
    io.check_output(out, STAGE, "export folder", kind="dir", files=OUT_FILES, inputs=[table, scenarios])
    smeta = io.read_meta(scenarios)
    proto = smeta.get("protocol") or {}
    if smeta.get("stage") != "balance" or proto.get("name") != schema.PROTOCOL_CSLSTM:
        raise InputError(scenarios, "not a cslstm sample set: make it with `xtrack balance TABLE --protocol cslstm`")
    scen, _ = io.read_parquet(scenarios, required=_SCEN_COLS, what="cslstm scenarios table")
    if smeta.get("inputs", {}).get("derived") != io.hash_file(table):
        raise InputError(table, f"not the table {scenarios.name} was made from (content hash differs)")
    meta = io.read_meta(table)
    recs = meta.get("recordings") or {}
    io.check_columns(table, [*NEEDED, schema.WIDTH_M, schema.VEHICLE_CLASS], "tracks / derived table")
    cfg = smeta["config"]
    st = Steps.at(float(proto["rate_hz"]), cfg["history_s"], cfg["future_s"], scenarios)
    jobs = jobs_of(recs, table)
    ds_by = {(tuple(d["recordings"]), d["carriageway"]): d["ds_id"] for d in proto["datasets"]}
    splits = track_splits(table, recs, tuple(cfg["split"]))
    scen = scen.select(_SCEN_COLS)
    args = []
    for job in jobs:
        ds_of = {k: v for (r, k), v in ds_by.items() if r == job.recordings}
        sel = pl.col(schema.RECORDING_ID).is_in(list(job.recordings))
        args.append((str(table), job, recs, st, int(cfg.get("max_lane", 0)), ds_of, scen.filter(sel),
                     splits.filter(sel)))
    traj: dict[str, list[np.ndarray]] = {s: [] for s in FILES}
    tracks: dict[str, list[pl.DataFrame]] = {s: [] for s in FILES}
    for tj, tr in map_ordered(_export_job, args, workers, "export-mat", owner=out):
        for s in FILES:
            part = tj.filter(pl.col(schema.SPLIT) == s).drop(schema.SPLIT)
            if part.height:
                traj[s].append(part.to_numpy())
            tracks[s].append(tr.filter(pl.col(schema.SPLIT) == s).drop(schema.SPLIT))
    file_meta = {"format": FORMAT, "rate_hz": st.rate_hz, "loader": st.loader_args(), "units": "ft",
                 "frame": "X lateral to the right of travel, Y along travel, front centre, per dataset (cos, sin "
                          "of the travel direction in the source frame)",
                 "datasets": proto["datasets"], "max_lane": int(cfg.get("max_lane", 0))}
    out.mkdir(parents=True, exist_ok=True)
    io.write_manifest(out, STAGE, OUT_FILES)
    counts = {}
    for s, name in FILES.items():
        tr = pl.concat(tracks[s]) if tracks[s] else pl.DataFrame()
        with io.atomic_path(out / name) as tmp:
            counts[s] = _write_split(tmp, s, traj[s], tr, file_meta)
    files = ", ".join(f"{FILES[s]} {c['samples']} samples / {c['vehicles']} vehicles" for s, c in counts.items())
    print(f"export-mat: {files} -> {out}; read with ngsimDataset(path, t_h={st.history}, t_f={st.future}, "
          f"d_s={st.step})")
    return {"counts": counts, "loader": st.loader_args()}
