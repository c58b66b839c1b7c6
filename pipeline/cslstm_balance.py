"""``xtrack balance --protocol cslstm``: the literature's sample set (the rules: ``pipeline.cslstm``) written
as a scenarios table, one scenario per sample."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.cslstm import CARRIAGEWAY, NEEDED, SAMPLE, Job, Steps, dataset_table, jobs_of, read_job
from xtrack.pipeline.cslstm_split import row_splits, split_group, split_rules
from xtrack.pipeline.duplicates import X0_M, Y0_M, drop_duplicate_scenes
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io import check_columns, recording_ids
from xtrack.pipeline.runner import map_ordered


def _samples_job(path: str, job: Job, recs: dict, st: Steps, max_lane: int, rules: dict
                 ) -> tuple[pl.DataFrame, list]:
    df = read_job(path, job, NEEDED)
    if df.height == 0:
        return pl.DataFrame(), []
    t, dirs = dataset_table(df, recs, st, max_lane, path)
    t = t.filter(pl.col(SAMPLE))
    split = row_splits(t[schema.RECORDING_ID], t[schema.TRACK_ID].to_numpy(), recs, rules)
    groups = {r: split_group(recs[r]) for r in job.recordings}
    cols = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME, schema.T_S, schema.X_M, schema.Y_M, CARRIAGEWAY,
            schema.VEH_ID, schema.LAT_MANEUVER, schema.LON_MANEUVER]
    return t.select(cols).with_columns(
        pl.Series(schema.SPLIT, split).replace_strict(dict(enumerate(schema.SPLITS)), return_dtype=pl.String),
        pl.col(schema.RECORDING_ID).replace_strict(groups, return_dtype=pl.String).alias(schema.SPLIT_GROUP)), dirs


_LAT_NAMES = {1: schema.KEEP_LANE, 2: schema.LANE_CHANGE_LEFT, 3: schema.LANE_CHANGE_RIGHT}


def _scenario_rows(df: pl.DataFrame, ds_map: dict[int, int], keep_position: bool) -> pl.DataFrame:
    """A job's samples as scenario rows (no scenario_id yet); the t0 position kept for the duplicate check."""
    out = df.with_columns(
        pl.col(CARRIAGEWAY).replace_strict(ds_map, return_dtype=pl.Int64).alias(schema.DS_ID),
        pl.col(schema.LAT_MANEUVER).replace_strict(_LAT_NAMES, return_dtype=pl.String).alias(schema.MANEUVER),
    ).rename({schema.FRAME: schema.T0_FRAME, schema.T_S: schema.T0_S, schema.X_M: X0_M, schema.Y_M: Y0_M})
    return out if keep_position else out.drop(X0_M, Y0_M)


def _count(counts: dict, groups: dict, part: pl.DataFrame) -> None:
    for sp, man, n in part.group_by(schema.SPLIT, schema.MANEUVER).len().iter_rows():
        counts[sp][man] += int(n)
    for sp, g in part.select(schema.SPLIT, schema.SPLIT_GROUP).unique().iter_rows():
        groups[sp].add(g)


def balance_cslstm(derived: Path, out: Path, cfg, workers: int = 1, group_split: dict[str, str] | None = None
                   ) -> dict:
    """``balance`` under the cslstm protocol: every sample of the literature's set as a scenario
    (``pipeline.cslstm``), ``schema.SCENARIOS`` + ``schema.CSLSTM_SCENARIOS`` columns; metadata as the paper
    protocol's plus "protocol": {"name", "rate_hz", "loader", "duplicates_dropped", "datasets": [{"ds_id", "recordings",
    "carriageway", "cos", "sin"}], "split"}. Streamed job by job (one recording in memory) unless a split
    group spans several recordings (overlapping scenes, or files read from a .mat), whose repeated samples are
    found over the whole set.

    ``group_split`` ({split group: split}, ``BalanceConfig.cslstm_split == "groups"``): every sample takes
    its group's split instead of the vehicle-id split; a group it does not name (one the paper's candidates
    never reach: its scenes are shorter than a whole 8 s window, so no paper window is in it) is train.
    Groups share no vehicle and no time, so neither choice leaks."""
    io.check_output(out, "balance", "scenarios table", inputs=[derived])
    meta = io.read_meta(derived)
    check_columns(derived, NEEDED, "tracks / derived table")
    recs = meta.get("recordings") or {}
    recording_ids(derived, meta, "derived table")
    jobs = jobs_of(recs, derived)
    rate = float(next(iter(recs.values()))["frame_rate_hz"])
    st = Steps.at(rate, cfg.history_s, cfg.future_s, derived)
    rules = split_rules(derived, recs, cfg.split)
    if group_split is not None:
        rules = {g: group_split.get(g, schema.SPLITS[0]) for g in rules}
    group_recs: dict[str, int] = {}
    for m in recs.values():
        group_recs[split_group(m)] = group_recs.get(split_group(m), 0) + 1
    shared = {g for g, n in group_recs.items() if n > 1}
    results = map_ordered(_samples_job, [(str(derived), j, recs, st, cfg.max_lane, rules) for j in jobs], workers,
                          "balance cslstm", owner=out)
    counts = {sp: dict.fromkeys(schema.MANEUVERS, 0) for sp in schema.SPLITS}
    groups: dict[str, set] = {sp: set() for sp in schema.SPLITS}
    datasets, n_ds, n_all, n_kept = [], 0, 0, 0
    cols = schema.SCENARIOS + schema.CSLSTM_SCENARIOS

    def add_datasets(job: Job, dirs) -> dict[int, int]:
        nonlocal n_ds
        ds_map = {}
        for k, (c, s) in enumerate(dirs):
            n_ds += 1
            ds_map[k] = job.mat_ds_id if job.mat_ds_id is not None else n_ds
            datasets.append({"ds_id": ds_map[k], "recordings": list(job.recordings), "carriageway": k,
                             "cos": c, "sin": s})
        return ds_map

    def numbered(part: pl.DataFrame, start: int) -> pl.DataFrame:
        idx = pl.int_range(start, start + part.height, dtype=pl.Int64).alias(schema.SCENARIO_ID)
        return schema.conform(part.with_columns(idx), cols)

    with io.ParquetStreamWriter(out, None) as w:
        if not shared:
            for job, (df, dirs) in zip(jobs, results):
                ds_map = add_datasets(job, dirs)
                if df.height:
                    part = _scenario_rows(df, ds_map, keep_position=False)
                    w.write(numbered(part, n_kept))
                    _count(counts, groups, part)
                    n_all += part.height
                    n_kept += part.height
        else:
            parts = []
            for job, (df, dirs) in zip(jobs, results):
                ds_map = add_datasets(job, dirs)
                if df.height:
                    parts.append(_scenario_rows(df, ds_map, keep_position=True))
            cand = pl.concat(parts) if parts else pl.DataFrame()
            if cand.height:
                n_all = cand.height
                many = pl.col(schema.SPLIT_GROUP).is_in(list(shared))
                # the earlier dataset keeps a repeated sample
                dedup = drop_duplicate_scenes(cand.filter(many).sort(schema.DS_ID, schema.TRACK_ID, schema.T0_FRAME))
                cand = (pl.concat([cand.filter(~many), dedup]).drop(X0_M, Y0_M)
                        .sort(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME))
                w.write(numbered(cand, 0))
                _count(counts, groups, cand)
                n_kept = cand.height
        if n_kept == 0:
            raise InputError(derived, f"no track holds {cfg.history_s:g} s of history and a future step: no samples")
        out_meta = {
            "stage": "balance",
            "config": json.loads(json.dumps(asdict(cfg))),
            "recordings": recs,
            "inputs": {"derived": io.hash_file(derived)},
            "counts": counts,
            "candidates": counts,
            "groups": {sp: len(g) for sp, g in groups.items()},
            "protocol": {"name": schema.PROTOCOL_CSLSTM, "rate_hz": rate, "loader": st.loader_args(),
                         "duplicates_dropped": n_all - n_kept, "datasets": datasets,
                         "split": cfg.cslstm_split},
        }
        w.set_meta(out_meta)
    per_split = ", ".join(f"{sp} {sum(counts[sp].values())}" for sp in schema.SPLITS)
    print(f"balance cslstm: {n_kept} samples ({per_split}), {len(datasets)} dataset(s), {n_all - n_kept} repeated "
          f"sample(s) of overlapping scenes dropped; read the export with ngsimDataset(path, t_h={st.history}, "
          f"t_f={st.future}, d_s={st.step})")
    return out_meta
