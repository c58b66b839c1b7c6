"""window stage: derived.parquet + scenarios.parquet -> windows.parquet (model-ready fixed-size arrays).

For each scenario (target track, anchor ``t0`` = last observed frame) the stage samples the source rows at
the model rate by **decimation aligned at t0**: with ``d = source_rate / rate_hz`` (must be an integer,
else InputError "rate 25 Hz is not a multiple of 7 Hz"),

* history frames ``t0 - d*(T_h-1) .. t0`` step ``d``, ``T_h = history_s*rate_hz + 1`` (16 at 5 Hz / 3 s);
* future frames ``t0 + d .. t0 + d*T_f``, ``T_f = future_s*rate_hz`` (25 at 5 Hz / 5 s).

``history_s``/``future_s`` come from the scenarios file's balance config.

Slots (S = 9): 0 = target, 1..8 = the ids in the target's row at t0 in ``schema.NEIGHBOUR_COLUMNS`` order.
A neighbour slot is *real* when that vehicle has a row at t0; its history is gathered at the same frames
(frames where it has no row: ``hist_mask`` False and zeros). A missing neighbour (null id, or no row at
t0) is, with ``neighbours="ghost"`` (the paper's choice, default), filled with a copy of the target's
hist_traj/hist_kin/hist_mask and flagged ``slot_valid`` True, ``slot_ghost`` True, ``slot_track_id`` -1;
with ``neighbours="mask"`` it is zeros with ``slot_valid`` and ``hist_mask`` False.

Local frame (``pipeline.frames``): origin = target centre at the first history step, rotation =
``driving_dir_rad`` of that row, ``y_sign`` = +1 for y-down sources (highD) and -1 for y-up ones.
Arrays: each one's dtype, shape, unit and meaning is the window contract's (``model.contract.WINDOW``, the
table in docs/CONTRACTS.md's Windows section); stored flat as ``pl.Array(dtype, prod(shape))``. How the
stage fills them, where the contract does not say:

* the local yaw rate is ``y_sign * yaw_rate`` (+ = turning right); hist_lane_offset is ``lane_offset_m``
  (0, and hist_lane_known False, where unknown); absent slots hold zeros
* fut_mask: scenarios of the paper's protocol always have their whole future (a missing row is an error);
  those of the literature's (``balance --protocol cslstm``) keep tracks that end before the horizon, as the
  reference loader does: missing steps are zeros and False (the first step always exists)
* the CS-LSTM social grid at t0 (``model.constants``: 13 rows of 15 ft x 3 lanes), filled, as in the
  reference code's ``preprocess_data.m``, from **every** vehicle at frame t0 of the target's recording
  (not only the 8 slots) that drives in the target's direction (driving directions less than 90 deg apart)
  in the target's lane (column 1) or a lane whose ``lane_id`` differs by one (column 0 when it is to the
  left of the target at t0, local y < 0, else column 2: lane numbering runs either way across sources),
  with longitudinal offset ``dlon`` (local x of the vehicle minus local x of the target at t0) within
  ``|dlon| < 90 ft``: ``row = round((dlon_ft + 90) / 15)`` (halves round up), so **row 0 is the furthest
  behind (-90 ft), row 6 alongside, row 12 the furthest ahead (+90 ft)**; ``cell = row*3 + col``. A cell
  holds one vehicle (the reference keeps whichever it met last): the one nearest the cell's centre, ties
  to the smaller track id. A vehicle whose kinematics at t0 are null is left out.
  A cell's grid_hist / grid_mask are gathered exactly like a slot's hist_traj / hist_mask (partial
  histories stay partial; the reference drops a neighbour without a full history).

Metadata: {"stage": "window", "config", "recordings", "inputs", "t_hist", "t_fut", "dt_s", "rate_hz",
"ghost_mode", "history_s", "future_s", "protocol" (the scenarios' sample-set protocol),
"array_shapes": {name: concrete shape}}.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from xtrack.model import contract
from xtrack.model.config_fields import setting
from xtrack.model.constants import GRID_CELL_FT, GRID_COLS, GRID_HALF_EXTENT_FT, GRID_ROWS
from xtrack.pipeline import io, schema
from xtrack.pipeline import window_gather as wg
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.frames import heading_to_local, source_to_local, y_sign_for
from xtrack.pipeline.io import check_columns, read_recording, recording_ids
from xtrack.pipeline.runner import map_ordered

GHOST, MASK = "ghost", "mask"
NEIGHBOURS = (GHOST, MASK)  # how missing neighbour slots are filled (``--neighbours``)
#: the stage whose files these are (``io.check_output``: a windows path may only hold one of them)
STAGE = "window"
#: what a windows file is called in messages
WHAT = "windows file"

#: derived columns the window stage reads
NEEDED = [
    schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME, schema.X_M, schema.Y_M, schema.SPEED_MPS,
    schema.HEADING_RAD, schema.A_LON_MPS2, schema.YAW_RATE_RPS, schema.DRIVING_DIR_RAD,
    schema.LENGTH_M, schema.WIDTH_M, schema.LANE_ID, *schema.NEIGHBOUR_COLUMNS,
]
#: optional derived columns (read as null where an older file lacks them)
OPTIONAL = [schema.LANE_OFFSET_M]
SCEN_NEEDED = [schema.SCENARIO_ID, schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME, schema.MANEUVER,
               schema.SPLIT]
CHUNK = 8192  # scenarios per vectorised block: bounds memory at ~100 MB per block
#: bytes a block holds at least per value of its windows' arrays (one float64 copy; the check it serves
#: refuses geometry that is off by orders of magnitude, so it errs low rather than refuse a real run)
_BLOCK_BYTES_PER_VALUE = 8


@dataclass(frozen=True)
class WindowConfig:
    """rate_hz: model sample rate (Hz); neighbours: 'ghost' or 'mask' for missing neighbour slots."""

    # help, choices and bounds are the command line's too (``cli.options``); validate checks them
    rate_hz: float = setting(schema.RATE_HZ, "model sample rate, Hz (divides the source rate)",
                             lo=schema.FRAME_RATE_RANGE_HZ[0], hi=schema.FRAME_RATE_RANGE_HZ[1])
    neighbours: str = setting(GHOST, "missing neighbour slots: ghost (copy the target) or mask",
                              choices=NEIGHBOURS)

    def validate(self) -> WindowConfig:
        if self.neighbours not in NEIGHBOURS:
            raise InputError(None, f"--neighbours must be {' or '.join(NEIGHBOURS)}, got {self.neighbours!r}")
        if not 0 < self.rate_hz < math.inf:
            raise InputError(None, f"--rate-hz must be a finite number > 0, got {self.rate_hz}")
        lo, hi = schema.FRAME_RATE_RANGE_HZ
        if not lo <= self.rate_hz <= hi:
            raise InputError(None, f"--rate-hz must be in {lo:g}..{hi:g} Hz, got {self.rate_hz:g}")
        return self


def steps(history_s: float, future_s: float, rate_hz: float) -> tuple[int, int]:
    """(T_h, T_f) for the horizons at ``rate_hz``; InputError when they are not whole sample counts."""
    h, f = history_s * rate_hz, future_s * rate_hz
    if abs(h - round(h)) > 1e-6 or abs(f - round(f)) > 1e-6:
        raise InputError(None, f"history {history_s:g} s / future {future_s:g} s are not whole samples "
                               f"at {rate_hz:g} Hz")
    return int(round(h)) + 1, int(round(f))


def decimation(src_hz: float, rate_hz: float, path) -> int:
    """Source frames per model step; InputError unless ``src_hz`` is an integer multiple of ``rate_hz``."""
    d = src_hz / rate_hz
    if d < 1 - 1e-9 or abs(d - round(d)) > 1e-6:
        raise InputError(path, f"source rate {src_hz:g} Hz is not an integer multiple of the model rate "
                               f"{rate_hz:g} Hz (choose a --rate-hz that divides {src_hz:g})")
    return int(round(d))


def array_shapes(t_hist: int, t_fut: int) -> dict[str, tuple[int, ...]]:
    """Concrete shape of every ``schema.WINDOW_ARRAYS`` entry."""
    return {a.name: a.concrete(contract.sizes(t_hist, t_fut)) for a in contract.WINDOW if a.shape}


def window_frame(
    derived: pl.DataFrame, scen: pl.DataFrame, y_axis_up: bool, d: int, t_hist: int, t_fut: int,
    ghost: bool, path=None, short_futures: bool = False,
) -> pl.DataFrame:
    """windows rows (``schema.WINDOW_SCALARS`` + flat ``schema.WINDOW_ARRAYS``) for one recording.

    ``derived``: that recording's rows sorted by (track, frame); ``scen``: its scenarios; ``d``: source
    frames per model step; ``short_futures``: a target's missing future rows are masked (``fut_mask``)
    instead of refused. Output rows follow ``scen`` order.
    """
    track = derived[schema.TRACK_ID].to_numpy()
    frame = derived[schema.FRAME].to_numpy()
    feats = {c: derived[c].to_numpy().astype(np.float64, copy=False) for c in (
        schema.X_M, schema.Y_M, schema.SPEED_MPS, schema.HEADING_RAD, schema.A_LON_MPS2, schema.YAW_RATE_RPS,
        schema.DRIVING_DIR_RAD, schema.LENGTH_M, schema.WIDTH_M)}
    lane_off = (derived[schema.LANE_OFFSET_M] if schema.LANE_OFFSET_M in derived.columns
                else pl.Series(np.full(derived.height, np.nan)))
    feats[schema.LANE_OFFSET_M] = lane_off.cast(pl.Float64).fill_null(np.nan).to_numpy()
    nb = derived.select(schema.NEIGHBOUR_COLUMNS)  # (N, 8) ids, gathered at the targets' t0 rows only
    lane = derived[schema.LANE_ID].fill_null(-(2**31)).to_numpy().astype(np.int64)
    by_frame = np.argsort(frame, kind="stable")  # the rows of every frame, for the social grid
    ys = y_sign_for(y_axis_up)
    rows = wg.Rows(track, frame, feats, lane, by_frame, frame[by_frame])
    parts = []
    for lo in range(0, scen.height, CHUNK):
        sc = scen.slice(lo, CHUNK)
        parts.append(_window_block(rows, nb, sc, ys, d, t_hist, t_fut, ghost, path, short_futures))
    return pl.concat(parts) if parts else pl.DataFrame()


def _window_block(rows: wg.Rows, nb, sc, ys, d, t_hist, t_fut, ghost, path, short_futures=False) -> pl.DataFrame:
    track, frame, feats = rows.track, rows.frame, rows.feats
    B, S = sc.height, schema.N_SLOTS
    tgt = sc[schema.TRACK_ID].to_numpy()
    t0 = sc[schema.T0_FRAME].to_numpy()
    hist_frames = t0[:, None] + d * np.arange(-(t_hist - 1), 1)[None, :]  # (B, T_h)
    fut_frames = t0[:, None] + d * np.arange(1, t_fut + 1)[None, :]  # (B, T_f)

    i_t0 = wg.lookup(track, frame, tgt, t0)
    if (i_t0 < 0).any():
        b = int(np.flatnonzero(i_t0 < 0)[0])
        raise InputError(path, f"scenario {sc[schema.SCENARIO_ID][b]} references track {tgt[b]} at frame "
                               f"{t0[b]}, which is not in the derived table")
    nb_t0 = np.stack([c.fill_null(-1).to_numpy() for c in nb[i_t0].get_columns()], axis=1)  # (B, 8)
    slot_ids = np.concatenate([tgt[:, None], nb_t0], axis=1)  # (B, S)
    real = np.concatenate([np.ones((B, 1), bool), wg.lookup(track, frame, slot_ids[:, 1:], t0[:, None]) >= 0], 1)
    slot_ids = np.where(real, slot_ids, -1)
    ih = wg.lookup(track, frame, slot_ids[:, :, None], hist_frames[:, None, :])  # (B, S, T_h)
    i_f = wg.lookup(track, frame, tgt[:, None], fut_frames)  # (B, T_f)
    fut_mask = i_f >= 0
    if short_futures:  # a track that ends before the horizon: its missing steps are masked, not refused
        fut_mask &= ~np.isnan(feats[schema.SPEED_MPS][np.maximum(i_f, 0)])
        i_f = np.where(fut_mask, i_f, i_f[:, :1])  # any existing row: its values are zeroed below
    tgt_rows = np.concatenate([ih[:, 0], i_f], axis=1)
    bad = (tgt_rows < 0).any(1) | np.isnan(feats[schema.SPEED_MPS][np.maximum(tgt_rows, 0)]).any(1)
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        raise InputError(path, f"scenario {sc[schema.SCENARIO_ID][b]}: track {tgt[b]} lacks derived rows for "
                               f"frames {hist_frames[b, 0]}..{fut_frames[b, -1]} around t0 {t0[b]}")
    origin = np.stack([feats[schema.X_M][ih[:, 0, 0]], feats[schema.Y_M][ih[:, 0, 0]]], axis=1)  # (B, 2)
    rot = feats[schema.DRIVING_DIR_RAD][ih[:, 0, 0]]  # (B,)
    # a real neighbour's sample with null kinematics (a too-short segment) counts as missing
    hist_traj, mask, tgt_xy = wg.hist_traj(feats, ih, origin, rot, ys)
    g = np.maximum(ih, 0)
    a_lon = feats[schema.A_LON_MPS2][g]
    yaw = ys * feats[schema.YAW_RATE_RPS][g]
    hist_kin = np.where(mask[..., None], np.stack([a_lon, yaw], axis=-1), 0.0)
    hist_heading = np.where(mask, heading_to_local(feats[schema.HEADING_RAD][g], rot[:, None, None], ys), 0.0)
    off = feats[schema.LANE_OFFSET_M][g]
    lane_known = mask & np.isfinite(off)
    hist_lane_offset = np.where(lane_known, off, 0.0)
    size = np.stack([feats[schema.LENGTH_M][g[:, :, -1]], feats[schema.WIDTH_M][g[:, :, -1]]], axis=-1)  # (B, S, 2)
    size = np.where(real[:, :, None], size, 0.0)

    slot_valid = real.copy()
    slot_ghost = np.zeros((B, S), bool)
    if ghost:
        gh = ~real
        slot_ghost = gh
        slot_valid = np.ones((B, S), bool)
        hist_traj = np.where(gh[:, :, None, None], hist_traj[:, :1], hist_traj)
        hist_kin = np.where(gh[:, :, None, None], hist_kin[:, :1], hist_kin)
        hist_heading = np.where(gh[:, :, None], hist_heading[:, :1], hist_heading)
        hist_lane_offset = np.where(gh[:, :, None], hist_lane_offset[:, :1], hist_lane_offset)
        lane_known = np.where(gh[:, :, None], lane_known[:, :1], lane_known)
        size = np.where(gh[:, :, None], size[:, :1], size)
        mask = np.where(gh[:, :, None], mask[:, :1], mask)

    # social grid at t0 (last history step), from every vehicle in its extent
    ht = ih[:, 0, -1]  # target row at t0
    grid_tid = wg.social_grid(rows, tgt, t0, ht, origin, rot, ys, tgt_xy)
    grid_hist, grid_mask = wg.grid_hist(rows, grid_tid, hist_frames, origin, rot, ys)
    in_cell = (grid_tid[:, None, :] == slot_ids[:, 1:, None]) & real[:, 1:, None]  # (B, S-1, G)
    grid = np.concatenate([np.full((B, 1), -1), np.where(in_cell.any(-1), in_cell.argmax(-1), -1)], 1)

    init_xy = tgt_xy
    init_h = heading_to_local(feats[schema.HEADING_RAD][ht], rot, ys)
    init_state = np.stack([init_xy[:, 0], init_xy[:, 1], feats[schema.SPEED_MPS][ht], init_h], axis=1)
    fxy = np.stack([feats[schema.X_M][i_f], feats[schema.Y_M][i_f]], axis=-1)
    fut_xy = source_to_local(fxy, origin[:, None, :], rot[:, None], ys)
    fut_kin = np.stack([feats[schema.A_LON_MPS2][i_f], ys * feats[schema.YAW_RATE_RPS][i_f]], axis=-1)
    fut_state = np.stack([feats[schema.SPEED_MPS][i_f],
                          heading_to_local(feats[schema.HEADING_RAD][i_f], rot[:, None], ys)], axis=-1)
    if short_futures:
        fut_xy, fut_kin, fut_state = (np.where(fut_mask[..., None], a, 0.0) for a in (fut_xy, fut_kin, fut_state))

    arrays = {
        schema.HIST_TRAJ: hist_traj, schema.HIST_KIN: hist_kin, schema.HIST_MASK: mask,
        schema.SLOT_VALID: slot_valid, schema.SLOT_GHOST: slot_ghost,
        schema.SLOT_TRACK_ID: np.where(slot_ghost, -1, slot_ids), schema.GRID_CELL: grid,
        schema.FUT_XY: fut_xy, schema.FUT_KIN: fut_kin, schema.FUT_STATE: fut_state,
        schema.INIT_STATE: init_state, schema.ORIGIN_XY: origin,
        schema.HIST_FRAMES: hist_frames, schema.FUT_FRAMES: fut_frames,
        schema.HIST_HEADING: hist_heading, schema.HIST_LANE_OFFSET: hist_lane_offset,
        schema.HIST_LANE_KNOWN: lane_known, schema.SLOT_SIZE: size,
        schema.GRID_TRACK_ID: grid_tid, schema.GRID_HIST: grid_hist, schema.GRID_MASK: grid_mask,
        schema.FUT_MASK: fut_mask,
    }
    man = sc[schema.MANEUVER]
    unknown = ~man.is_in(list(schema.MANEUVERS))
    if unknown.any():
        raise InputError(path, f"unknown maneuver label {man.filter(unknown)[0]!r}")
    scal = sc.select(
        schema.SCENARIO_ID, schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME, schema.MANEUVER,
        pl.col(schema.MANEUVER).replace_strict({m: i for i, m in enumerate(schema.MANEUVERS)},
                                               return_dtype=pl.Int64).alias(schema.MANEUVER_IDX),
        schema.SPLIT,
        pl.Series(schema.ROT_RAD, rot), pl.lit(ys, dtype=pl.Float64).alias(schema.Y_SIGN),
    )
    out = schema.conform(scal, schema.WINDOW_SCALARS)
    cols = []
    for name, (dt, _) in schema.WINDOW_ARRAYS.items():
        a = np.ascontiguousarray(arrays[name].astype(dt, copy=False).reshape(B, -1))
        cols.append(pl.Series(name, a, dtype=pl.Array(schema.POLARS_DTYPES[dt], a.shape[1])))
    return out.with_columns(cols)


def _window_job(derived_path: str, scen: pl.DataFrame, rec_json: dict, cfg: WindowConfig,
                t_hist: int, t_fut: int, d: int, short_futures: bool = False) -> pl.DataFrame:
    rec_id = rec_json["recording_id"]
    have = set(pq.read_schema(derived_path).names)
    df = read_recording(derived_path, rec_id, NEEDED + [c for c in OPTIONAL if c in have])
    if df.height == 0:
        raise InputError(derived_path, f"scenarios reference recording {rec_id}, which has no rows")
    # null is "unknown" (masked in the windows); a NaN or inf was put there by something else
    io.refuse_non_finite(df, derived_path, ident=(schema.TRACK_ID, schema.FRAME), what=f"recording {rec_id}: ")
    return window_frame(df, scen, rec_json["y_axis_up"], d, t_hist, t_fut, cfg.neighbours == GHOST, derived_path,
                        short_futures)


def window(derived: str | Path, scenarios: str | Path, out: str | Path, cfg: WindowConfig = WindowConfig(),
           workers: int = 1) -> dict:
    """Run the window stage; write ``out`` atomically; return its metadata."""
    cfg.validate()
    derived, scenarios, out = Path(derived), Path(scenarios), Path(out)
    check_windows_output(out, inputs=[derived, scenarios])
    dmeta = io.read_meta(derived)
    check_columns(derived, NEEDED, "derived table (run `xtrack derive` first)")
    sc, smeta = io.read_parquet(scenarios, required=SCEN_NEEDED, what="scenarios table")
    bcfg = smeta.get("config", {})
    if smeta.get("stage") != "balance" or "history_s" not in bcfg or "future_s" not in bcfg:
        raise InputError(scenarios, "not a scenarios artifact (no balance config in its metadata)")
    recs = dmeta.get("recordings") or {}
    recording_ids(derived, dmeta, "derived table")
    missing = sorted(set(sc[schema.RECORDING_ID].unique().to_list()) - set(recs))
    if missing:
        raise InputError(scenarios, f"scenarios reference recording(s) not in {derived.name}: "
                                    f"{', '.join(missing[:5])}")
    t_hist, t_fut = steps(bcfg["history_s"], bcfg["future_s"], cfg.rate_hz)
    # a block of windows in memory at a time (per worker): refuse geometry that cannot fit (a scenarios
    # table whose metadata asks for 1e300 s of history) before any array is made
    per_window = sum(math.prod(s) for s in array_shapes(t_hist, t_fut).values()) * _BLOCK_BYTES_PER_VALUE
    block = min(CHUNK, sc.group_by(schema.RECORDING_ID).len()["len"].max() or 0)
    io.check_memory(scenarios, per_window * block * max(1, workers),
                    f"windows of {t_hist:.3g} history and {t_fut:.3g} future steps (history_s / future_s)")
    protocol = bcfg.get("protocol", schema.PROTOCOL_PAPER)
    short = protocol == schema.PROTOCOL_CSLSTM
    sc = sc.sort(schema.SCENARIO_ID)
    rec_order = sc[schema.RECORDING_ID].unique(maintain_order=True).to_list()
    jobs = []
    for r in rec_order:
        d = decimation(recs[r]["frame_rate_hz"], cfg.rate_hz, derived)
        jobs.append((str(derived), sc.filter(pl.col(schema.RECORDING_ID) == r), recs[r], cfg, t_hist, t_fut, d,
                     short))
    meta = {
        "stage": STAGE,
        "config": asdict(cfg),
        "recordings": {r: recs[r] for r in sorted(set(rec_order))},
        "inputs": {"derived": io.hash_file(derived), "scenarios": io.hash_file(scenarios)},
        "t_hist": t_hist, "t_fut": t_fut, "dt_s": 1.0 / cfg.rate_hz, "rate_hz": cfg.rate_hz,
        "ghost_mode": cfg.neighbours, "history_s": bcfg["history_s"], "future_s": bcfg["future_s"],
        "protocol": protocol,
        "array_shapes": {k: list(v) for k, v in array_shapes(t_hist, t_fut).items()},
        "grid": {"rows": GRID_ROWS, "cols": GRID_COLS, "cell_ft": GRID_CELL_FT, "half_extent_ft": GRID_HALF_EXTENT_FT,
                 "row0": "furthest behind (-90 ft)", "col0": "left lane"},
    }
    n = 0
    with io.ParquetStreamWriter(out, meta) as w:
        for part in map_ordered(_window_job, jobs, workers, "window", owner=out):
            w.write(part)
            n += part.height
    print(f"window: {n} windows, T_h={t_hist}, T_f={t_fut}, dt={1 / cfg.rate_hz:g} s, neighbours={cfg.neighbours}",
          file=sys.stderr)
    return meta


def check_windows_output(out: str | Path, inputs=()) -> Path:
    """``io.check_output`` for a windows file at ``out``: absent or an earlier windows file."""
    return io.check_output(out, STAGE, WHAT, inputs=inputs)


def merge_windows(paths: list[Path], out: Path, split: str = "test") -> None:
    """Concatenate the ``split`` rows of every fold's windows file (same shapes and recordings) into ``out``,
    sorted by window key and renumbered (``scenario_id`` 0..N-1); metadata: the first fold's, with
    ``"crossval": {"folds", "split"}``."""
    from xtrack.pipeline.windows import read_windows_rows

    check_windows_output(out, inputs=paths)
    frames, meta = [], None
    for p in paths:
        df, m = read_windows_rows(p)
        meta = meta or m
        if m.get("array_shapes") != meta.get("array_shapes"):
            raise InputError(p, "fold windows differ in array shapes")
        frames.append(df.filter(pl.col(schema.SPLIT) == split))
    merged = pl.concat(frames).sort(*schema.WINDOW_KEY)
    merged = merged.with_columns(pl.int_range(merged.height, dtype=pl.Int64).alias(schema.SCENARIO_ID))
    io.write_parquet(merged, out, dict(meta, crossval={"folds": len(paths), "split": split}))
