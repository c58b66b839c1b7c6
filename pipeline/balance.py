"""balance stage: derived.parquet -> scenarios.parquet (labelled, leak-free split, class-balanced anchors).

1. **Candidates.** For every track, anchors ``t0`` (the last observed frame) every ``stride_s`` seconds,
   starting at the first frame with a full history, wherever the contiguous run of frames holding ``t0``
   covers the whole window ``[t0 - history_s, t0 + future_s]`` (no gap, no track end).
2. **Label** from the target's lane over the future horizon ``(t0, t0 + future_s]``: no ``lane_id``
   change -> ``keep_lane``; otherwise the *first* change decides left or right **geometrically**: the
   lateral displacement across the change (from 0.5 s before to 0.5 s after the change frame, clipped to
   the window) rotated into the local frame of that row's ``driving_dir_rad`` with the recording's
   ``y_axis_up`` (``pipeline.frames``, local y points to the right of travel): ``> 0`` ->
   ``lane_change_right``, else ``lane_change_left``. Lane-id arithmetic is not used because its sign
   differs per source (highD counts from the top of the image, NGSIM from the left of travel).
3. **Split groups** (no vehicle and no overlapping time span of a recording in two splits): a recording
   whose metadata has ``split_group`` (CommonRoad map index) puts all of its tracks in that group (shared
   by every recording with the same key). Otherwise the recording is cut into time segments of
   ``segment_s`` seconds (``frame // round(segment_s*rate)``); each track belongs to the segment holding
   its middle frame, and only anchors whose whole window lies inside that segment are kept, so windows of
   different groups never overlap in time.
4. **Assign** groups to train/val/test, stratified by class (see :func:`assign_splits`): groups holding
   the rarest classes are placed first, each into the split furthest below its target share ``split`` of
   every class. Anchors that repeat another scene of the same split group (CommonRoad cuts overlapping
   scenes from the same traffic) are dropped first (:func:`drop_duplicate_scenes`).
5. **Balance** each split (with ``folds``: the whole set, so the union of the test folds is balanced) to the class ratio ``ratio`` (default 1:1:1) by down-sampling the larger classes
   without replacement (``seed``). A class absent from a split is left out of that split's minimum (a
   warning is printed) rather than emptying the split. ``balance=False`` keeps every candidate.

``protocol="cslstm"`` replaces all of this by the literature's sample set (every frame with 3 s of history,
split by vehicle id, the reference's maneuver labels; ``pipeline.cslstm``).

Output: ``schema.SCENARIOS`` rows sorted by (recording_id, track_id, t0_frame), ``scenario_id`` = 0..N-1.
Metadata: {"stage": "balance", "config": asdict(BalanceConfig), "recordings", "inputs",
"counts": {split: {maneuver: n}} after balancing, "candidates": {split: {maneuver: n}} before}.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import polars as pl
from rich.table import Table

from xtrack.model.config_fields import setting
from xtrack.pipeline import io, schema
from xtrack.pipeline.derive import segments
from xtrack.pipeline.duplicates import X0_M, Y0_M, drop_duplicate_scenes
from xtrack.pipeline.errors import SEED_MAX, InputError, check_at_most, check_int
from xtrack.pipeline.frames import source_to_local, y_sign_for
from xtrack.pipeline.io import check_columns, read_recording, recording_ids
from xtrack.pipeline.runner import STDERR, map_ordered
from xtrack.pipeline.split_groups import MIN_FOLDS, assign_groups, bin_sizes, fold_problem

NEEDED = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME, schema.T_S, schema.X_M, schema.Y_M,
          schema.LANE_ID, schema.DRIVING_DIR_RAD]
#: the longest duration option, s (11.6 days: frame counts at any rate xtrack reads stay far inside int64)
MAX_DURATION_S = 1e6
#: the most cross-validation folds (each needs a split group of its own; see :func:`.split_groups.fold_problem`)
MAX_FOLDS = 1000
# the bounds of every duration setting (validate's "finite > 0" and ``check_at_most``)
_DURATION = {"lo": 0.0, "lo_open": True, "hi": MAX_DURATION_S}
LATERAL_SPAN_S = 0.5  # half-span around the lane-change frame used to measure the lateral displacement


@dataclass(frozen=True)
class BalanceConfig:
    """seed; stride_s, history_s, future_s, segment_s in seconds; ratio: per-class weights in MANEUVERS
    order; balance: down-sample to ``ratio``; split: train/val/test shares (any positive scale); folds /
    fold: grouped cross-validation (see :func:`assign_splits`); balance_train: False keeps every train
    candidate (val/test stay balanced); protocol: "paper" (the above) or "cslstm" (``pipeline.cslstm``: uses
    history_s, future_s, split and max_lane, which counts lanes beyond it as that lane; 6 for NGSIM US-101).
    cslstm_split (cslstm only): "vehicle" (the literature's split by vehicle id, ``split`` shares) or
    "groups": every sample in the split the paper protocol of this config assigns its split group (seed,
    split or folds / fold, stride_s and segment_s as above; a group without paper candidates is train), so
    the literature's samples can train models scored on the paper's windows of the same config without a
    leak; needs split groups from the source (CommonRoad map index, .mat files)."""

    # help, choices and bounds are the command line's too (``cli.options``); validate checks them
    seed: int = setting(0, "seed for the group shuffle and down-sampling", lo=0)
    stride_s: float = setting(0.2, "anchor spacing, seconds", **_DURATION)
    history_s: float = setting(schema.HISTORY_S, "observed history, seconds", **_DURATION)
    future_s: float = setting(schema.FUTURE_S, "prediction horizon, seconds", **_DURATION)
    segment_s: float = setting(60.0, "time-segment length for split groups (sources without split_group), "
                               "seconds", **_DURATION)
    ratio: tuple[float, float, float] = setting((1.0, 1.0, 1.0), f"class ratio {':'.join(schema.MANEUVERS)}")
    balance: bool = setting(True, "down-sample the classes to the ratio")
    split: tuple[float, float, float] = setting((70.0, 10.0, 20.0), "train:val:test shares")
    folds: int = setting(0, f"grouped N-fold cross-validation instead of --split (0: off; else at least "
                         f"{MIN_FOLDS})", lo=0, hi=MAX_FOLDS)
    fold: int = setting(0, "with --folds N: this fold (0..N-1) is test, the next one val")
    balance_train: bool = setting(True, "balance the train split too (paper) or keep every train candidate")
    protocol: str = setting(
        schema.PROTOCOL_PAPER, "sample set: paper (balanced anchors, the options above) or cslstm (the "
        "literature's: every frame with --history-s of history of every vehicle, split by vehicle id in --split "
        "shares, CS-LSTM's maneuver labels; for export-mat and evaluate --protocol cslstm)", choices=schema.PROTOCOLS)
    max_lane: int = setting(0, "cslstm: count lanes beyond this one as it (6 for NGSIM US-101, as "
                            "preprocess_data.m; 0: off)", lo=0)
    cslstm_split: str = setting(
        schema.CSLSTM_SPLIT_VEHICLE, "cslstm: split by vehicle id (vehicle, the literature's) or by whole split "
        "groups (groups: each sample where the paper protocol of the same --seed / --split / --folds / --fold "
        "puts its map segment, so models trained on these samples can be scored on the paper's windows)",
        choices=schema.CSLSTM_SPLITS)

    def validate(self) -> BalanceConfig:
        if self.protocol not in schema.PROTOCOLS:
            raise InputError(None, f"--protocol must be one of {', '.join(schema.PROTOCOLS)}, got {self.protocol!r}")
        if self.cslstm_split not in schema.CSLSTM_SPLITS:
            raise InputError(None, f"--cslstm-split must be one of {', '.join(schema.CSLSTM_SPLITS)}, got "
                                   f"{self.cslstm_split!r}")
        if self.protocol == schema.PROTOCOL_CSLSTM and self.folds and self.cslstm_split != schema.CSLSTM_SPLIT_GROUPS:
            raise InputError(None, "--folds: the cslstm protocol splits by vehicle id (--split), not in folds "
                                   "(--cslstm-split groups takes the folds' split groups)")
        if not (isinstance(self.max_lane, int) and self.max_lane >= 0):
            raise InputError(None, f"--max-lane must be an integer >= 0, got {self.max_lane}")
        if self.folds < 0 or 0 < self.folds < MIN_FOLDS:
            raise InputError(None, f"--folds must be 0 (no cross-validation) or >= {MIN_FOLDS}, got {self.folds}")
        if self.folds and not 0 <= self.fold < self.folds:
            raise InputError(None, f"--fold must be in 0..{self.folds - 1}, got {self.fold}")
        check_int(self.seed, "--seed", 0, SEED_MAX)
        check_int(self.folds, "--folds", 0, MAX_FOLDS)
        for name in ("stride_s", "history_s", "future_s", "segment_s"):
            if not 0 < getattr(self, name) < math.inf:
                raise InputError(None, f"--{name.replace('_', '-')} must be a finite number > 0, got "
                                       f"{getattr(self, name)}")
            check_at_most(getattr(self, name), f"--{name.replace('_', '-')}", MAX_DURATION_S, " s")
        if self.segment_s < self.history_s + self.future_s:
            raise InputError(None, f"--segment-s {self.segment_s:g} is shorter than one window "
                                   f"({self.history_s + self.future_s:g} s)")
        if len(self.ratio) != 3 or min(self.ratio) < 0 or max(self.ratio) <= 0:
            raise InputError(None, f"--ratio needs 3 non-negative weights, got {self.ratio}")
        if len(self.split) != 3 or min(self.split) < 0 or sum(self.split) <= 0:
            raise InputError(None, f"--split needs 3 non-negative shares, got {self.split}")
        return self


def parse_ratio(text: str, option: str) -> tuple[float, float, float]:
    """'70:10:20' -> (70.0, 10.0, 20.0); InputError naming ``option`` otherwise."""
    try:
        parts = tuple(float(p) for p in text.split(":"))
    except ValueError:
        parts = ()
    if len(parts) != 3 or min(parts) < 0 or sum(parts) <= 0:
        raise InputError(None, f"{option} must look like a:b:c with non-negative numbers, got {text!r}")
    return parts  # type: ignore[return-value]


def _frames(seconds: float, rate: float, what: str) -> int:
    n = seconds * rate
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise InputError(None, f"{what} {seconds:g} s is not a whole number of frames at {rate:g} Hz")
    return int(round(n))


def candidates_frame(df: pl.DataFrame, rec: dict, cfg: BalanceConfig) -> pl.DataFrame:
    """Labelled candidate anchors of one recording: recording_id, track_id, t0_frame, t0_s, maneuver,
    split_group (rows sorted by track, frame on input; output in the same order)."""
    rate = float(rec["frame_rate_hz"])
    hf = _frames(cfg.history_s, rate, "--history-s")
    ff = _frames(cfg.future_s, rate, "--future-s")
    st = _frames(cfg.stride_s, rate, "--stride-s")
    track = df[schema.TRACK_ID].to_numpy()
    frame = df[schema.FRAME].to_numpy()
    lane = df[schema.LANE_ID].to_numpy()
    n = df.height
    if n == 0:
        return _empty()
    seg_start, seg_len, pos = segments(track, frame)
    cand = (pos >= hf) & (pos + ff <= seg_len - 1) & ((pos - hf) % st == 0)

    if rec.get("split_group"):
        group = np.full(n, str(rec["split_group"]), dtype=object)
    else:
        F = max(1, int(round(cfg.segment_s * rate)))
        new_track = np.ones(n, bool)
        new_track[1:] = track[1:] != track[:-1]
        t_start = np.flatnonzero(new_track)
        t_end = np.append(t_start[1:], n) - 1
        tid = np.cumsum(new_track) - 1
        mid = (frame[t_start] + frame[t_end]) // 2  # per track
        k = (mid // F)[tid]  # per row: the track's segment
        cand &= (frame - hf >= k * F) & (frame + ff < (k + 1) * F)
        group = None
    idx = np.flatnonzero(cand)

    # first lane change after each row, within its segment (transitions inside a segment only)
    trans = np.zeros(n, bool)
    trans[1:] = (lane[1:] != lane[:-1]) & (pos[1:] > 0)
    first = np.minimum.accumulate(np.where(trans, np.arange(n), n)[::-1])[::-1]  # first transition >= i
    nxt = np.append(first[1:], n)[idx]  # first transition > i
    changes = nxt <= idx + ff
    r = int(round(LATERAL_SPAN_S * rate))
    c = np.where(changes, nxt, idx)
    a = np.maximum(c - r, idx - hf)
    b = np.minimum(c + r, idx + ff)
    x, y = df[schema.X_M].to_numpy(), df[schema.Y_M].to_numpy()
    rot = df[schema.DRIVING_DIR_RAD].to_numpy()[c]
    p_a = np.stack([x[a], y[a]], 1)
    lat = source_to_local(np.stack([x[b], y[b]], 1), p_a, rot, y_sign_for(bool(rec["y_axis_up"])))[:, 1]
    man = np.where(~changes, schema.KEEP_LANE, np.where(lat > 0, schema.LANE_CHANGE_RIGHT, schema.LANE_CHANGE_LEFT))

    if group is None:
        groups = np.char.add(f"{rec['recording_id']}#seg", k[idx].astype(str)) if idx.size else np.array([], str)
    else:
        groups = group[idx].astype(str)
    return pl.DataFrame({
        schema.RECORDING_ID: np.full(idx.size, rec["recording_id"], dtype=object).astype(str),
        schema.TRACK_ID: track[idx],
        schema.T0_FRAME: frame[idx],
        schema.T0_S: df[schema.T_S].to_numpy()[idx],
        schema.MANEUVER: man.astype(str),
        schema.SPLIT_GROUP: groups,
        X0_M: x[idx],
        Y0_M: y[idx],
    }, schema={schema.RECORDING_ID: pl.String, schema.TRACK_ID: pl.Int64, schema.T0_FRAME: pl.Int64,
               schema.T0_S: pl.Float64, schema.MANEUVER: pl.String, schema.SPLIT_GROUP: pl.String,
               X0_M: pl.Float64, Y0_M: pl.Float64})


def _empty() -> pl.DataFrame:
    return pl.DataFrame(schema={schema.RECORDING_ID: pl.String, schema.TRACK_ID: pl.Int64,
                                schema.T0_FRAME: pl.Int64, schema.T0_S: pl.Float64, schema.MANEUVER: pl.String,
                                schema.SPLIT_GROUP: pl.String, X0_M: pl.Float64, Y0_M: pl.Float64})


def assign_splits(cand: pl.DataFrame, cfg: BalanceConfig) -> pl.DataFrame:
    """Add ``split``: whole groups, stratified by class (:func:`.split_groups.assign_groups`).

    With ``cfg.folds = N`` (grouped N-fold cross-validation) groups go to N equal folds instead; fold
    ``cfg.fold`` is test, fold ``(fold + 1) % N`` is val and the rest is train, so running folds 0..N-1
    tests every group exactly once with a model that never saw it.
    """
    if cfg.folds:
        bins = assign_groups(cand, np.ones(cfg.folds), cfg.seed)
        name = {b: ("test" if b == cfg.fold else "val" if b == (cfg.fold + 1) % cfg.folds else "train")
                for b in range(cfg.folds)}
        assign = {g: name[b] for g, b in bins.items()}
    else:
        assign = {g: schema.SPLITS[b] for g, b in assign_groups(cand, np.asarray(cfg.split), cfg.seed).items()}
    return cand.with_columns(pl.col(schema.SPLIT_GROUP).replace_strict(assign, return_dtype=pl.String)
                             .alias(schema.SPLIT))


def class_counts(df: pl.DataFrame) -> dict[str, dict[str, int]]:
    """{split: {maneuver: n}} over every split and maneuver (zeros included)."""
    out = {s: dict.fromkeys(schema.MANEUVERS, 0) for s in schema.SPLITS}
    for s, m, c in df.group_by(schema.SPLIT, schema.MANEUVER).len().iter_rows():
        out[s][m] = int(c)
    return out


def balance_classes(df: pl.DataFrame, cfg: BalanceConfig) -> pl.DataFrame:
    """Down-sample within each split to the class ratio (rows must be in a deterministic order)."""
    rng = np.random.default_rng(cfg.seed + 1)
    # Cross-validation balances the whole set once, so the union of the test folds is the balanced set.
    split = df[schema.SPLIT].to_numpy() if not cfg.folds else np.full(df.height, "all", dtype=object)
    man = df[schema.MANEUVER].to_numpy()
    keep = np.zeros(df.height, bool)
    for s in (schema.SPLITS if not cfg.folds else ("all",)):
        idx = {m: np.flatnonzero((split == s) & (man == m)) for m in schema.MANEUVERS}
        present = [(m, w) for m, w in zip(schema.MANEUVERS, cfg.ratio) if w > 0 and idx[m].size]
        if not present:
            continue
        absent = [m for m, w in zip(schema.MANEUVERS, cfg.ratio) if w > 0 and not idx[m].size]
        if absent:
            print(f"balance: warning: split {s} has no {', '.join(absent)}; balanced over the other classes",
                  file=sys.stderr)
        k = min(idx[m].size / w for m, w in present)
        for m, w in present:
            take = int(np.floor(k * w + 1e-9))
            keep[np.sort(rng.choice(idx[m], size=take, replace=False))] = True
    if not cfg.balance_train:  # small data sets: learn from every train candidate, evaluate balanced
        keep |= df[schema.SPLIT].to_numpy() == "train"
    return df.filter(pl.Series(keep))


def _balance_job(path: str, rec: dict, cfg: BalanceConfig) -> pl.DataFrame:
    df = read_recording(path, rec["recording_id"], NEEDED)
    io.refuse_non_finite(df, path, ident=(schema.TRACK_ID, schema.FRAME), what=f"recording {rec['recording_id']}: ")
    return candidates_frame(df, rec, cfg)


def _print_counts(before: dict, after: dict) -> None:
    t = Table(title="scenarios per split (candidates -> kept)")
    t.add_column("split")
    for m in schema.MANEUVERS:
        t.add_column(m, justify="right")
    for s in schema.SPLITS:
        t.add_row(s, *(f"{before[s][m]} -> {after[s][m]}" for m in schema.MANEUVERS))
    STDERR.print(t)


def _read_derived(derived: Path) -> tuple[dict, dict, list[str]]:
    """(metadata, recordings, recording ids) of the derived table balance reads; InputError for a file that
    is not one (a tracks table has every column balance reads, but not derive's smoothing)."""
    meta = io.read_meta(derived)
    if meta.get("stage") != "derive":
        raise InputError(derived, f"not a derived table (its stage is {meta.get('stage')!r}): run `xtrack derive` "
                                  "on it first")
    check_columns(derived, NEEDED, "derived table")
    recs = meta["recordings"] if meta.get("recordings") else {}
    return meta, recs, recording_ids(derived, meta, "derived table")


def _candidates(derived: Path, recs: dict, rec_ids: list[str], cfg: BalanceConfig, workers: int,
                owner: Path | None) -> pl.DataFrame:
    """Every labelled candidate anchor, de-duplicated across scenes, sorted (recording, track, t0)."""
    jobs = [(str(derived), recs[r], cfg) for r in rec_ids]
    parts = list(map_ordered(_balance_job, jobs, workers, "balance", owner=owner))
    cand = pl.concat(parts) if parts else _empty()
    if cand.height == 0:
        raise InputError(derived, f"no track holds a full {cfg.history_s:g} s + {cfg.future_s:g} s window "
                                  "without gaps: no scenarios")
    cand = cand.sort(schema.RECORDING_ID, schema.TRACK_ID, schema.T0_FRAME)
    return drop_duplicate_scenes(cand).drop(X0_M, Y0_M)


def fold_sizes(derived: str | Path, cfg: BalanceConfig, workers: int = 1) -> list[int]:
    """Windows of each of the ``cfg.folds`` folds after balancing (the same for every ``cfg.fold``): what
    `crossval` checks before its first fold runs."""
    cand, _ = split_candidates(Path(derived), cfg, workers)
    return bin_sizes(cand, balance_classes(cand, cfg) if cfg.balance else cand, cfg.folds, cfg.seed)


def split_candidates(derived: Path, cfg: BalanceConfig, workers: int = 1, owner: Path | None = None
                     ) -> tuple[pl.DataFrame, dict]:
    """(the labelled candidate anchors of every recording, repeated scenes dropped, with their ``split``;
    the recordings' metadata): steps 1-4 of the module docstring."""
    _, recs, rec_ids = _read_derived(derived)
    return assign_splits(_candidates(derived, recs, rec_ids, cfg, workers, owner), cfg), recs


def group_splits(derived: Path, cfg: BalanceConfig, workers: int = 1, owner: Path | None = None) -> dict[str, str]:
    """{split group: split} as the paper protocol of ``cfg`` assigns them (``cslstm_split="groups"``).
    InputError where the source gives no split groups: its groups are time segments of tracks, which the
    literature's samples (every frame of a track) do not respect."""
    recs = io.read_meta(derived).get("recordings") or {}
    missing = sorted(r for r, m in recs.items() if not m.get("split_group"))
    if missing or not recs:
        raise InputError(derived, f"--cslstm-split groups needs split groups from the source (CommonRoad map "
                         f"index, .mat files); recording {missing[0] if missing else '-'} has none (its paper "
                         "split is by time segment)")
    cand, _ = split_candidates(derived, replace(cfg, protocol=schema.PROTOCOL_PAPER), workers, owner)
    return dict(cand.select(schema.SPLIT_GROUP, schema.SPLIT).unique().iter_rows())


def balance(derived: str | Path, out: str | Path, cfg: BalanceConfig = BalanceConfig(), workers: int = 1) -> dict:
    """Run the balance stage; write ``out`` atomically; return its metadata (with ``counts``).

    InputError (nothing written) when a split a model needs is empty: with ``folds``, any fold without a
    window (every fold is test once, val once and train otherwise); else the train split."""
    cfg.validate()
    derived, out = Path(derived), Path(out)
    if cfg.protocol == schema.PROTOCOL_CSLSTM:
        from xtrack.pipeline.cslstm_balance import balance_cslstm

        groups = None
        if cfg.cslstm_split == schema.CSLSTM_SPLIT_GROUPS:
            io.check_output(out, "balance", "scenarios table", inputs=[derived])
            groups = group_splits(derived, cfg, workers, out)
        return balance_cslstm(derived, out, cfg, workers, groups)
    io.check_output(out, "balance", "scenarios table", inputs=[derived])
    cand, recs = split_candidates(derived, cfg, workers, out)
    before = class_counts(cand)
    kept = balance_classes(cand, cfg) if cfg.balance else cand
    after = class_counts(kept)
    if cfg.folds:
        why = fold_problem(bin_sizes(cand, kept, cfg.folds, cfg.seed))
        if why is not None:
            raise InputError("--folds", why)
    elif not sum(after["train"].values()):
        raise InputError("--split", f"the train split is empty ({len(set(cand[schema.SPLIT_GROUP]))} split groups for "
                                    f"shares {':'.join(f'{v:g}' for v in cfg.split)}): nothing to train on")
    kept = kept.with_row_index(schema.SCENARIO_ID).with_columns(pl.col(schema.SCENARIO_ID).cast(pl.Int64))
    out_meta = {
        "stage": "balance",
        "config": json.loads(json.dumps(asdict(cfg))),  # tuples -> lists, as read back
        "recordings": recs,
        "inputs": {"derived": io.hash_file(derived)},
        "counts": after,
        "candidates": before,
        "groups": {s: int(kept.filter(pl.col(schema.SPLIT) == s)[schema.SPLIT_GROUP].n_unique())
                   for s in schema.SPLITS},
    }
    io.write_parquet(schema.conform(kept, schema.SCENARIOS), out, out_meta)
    _print_counts(before, after)
    return out_meta
