"""What one ``xtrack viz`` recording shows, read from artifacts only (never from a model).

:func:`load_scene` reads windows.parquet, predictions Parquet files (with their controls and rollout states
where the model wrote them), attention artifacts (the ``<pred>.attention.parquet`` sidecar beside each
predictions file, plus any given explicitly) and optionally a tracks/derived table, cross-checks them and
selects the windows of one recording into a :class:`Scene`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import polars as pl
import torch

from xtrack.model.batch import WindowBatch
from xtrack.pipeline import attention as attn
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.frames import local_to_source
from xtrack.pipeline.predictions import read_predictions
from xtrack.pipeline.windows import load_windows
from xtrack.viz.align import check_known, scatter_attention, scatter_modes, scatter_predictions
from xtrack.viz.config import VizConfig

KEYS = list(schema.WINDOW_KEY)
# Internal column of the vehicles table (not an artifact column).
_IS_TARGET = "_is_target"


@dataclass
class Scene:
    """Everything one recording shows; arrays are over the B selected windows and M models.

    hist_frames (B, T_h) / fut_frames (B, T_f) int64 source frames; stride_frames = source frames per step.
    pred_xy (M, B, T_f, 2) local m; pred_ctrl (M, B, T_f, 2) a_lon m/s^2, yaw rate rad/s; pred_state
    (M, B, T_f, 2) rollout speed m/s, local heading rad; each NaN where a model did not write it; all of
    the most likely mode (mode 0). mode_xy (M, B, K, T_f, 2) local m and mode_prob (M, B, K): every mode
    of every model, K the most modes of any model (NaN beyond a model's own; a single-mode model has mode
    0 of probability 1).
    attention: model -> (L, B, S, H) weights (NaN for windows the artifact does not cover).
    slot_ids (B, S) int64 track id per slot (-1 = none / ghost).
    vehicles: TRACK_ID, FRAME, X_M, Y_M, HEADING_RAD (source), LENGTH_M, WIDTH_M, VEHICLE_CLASS, sorted.
    """

    recording: schema.RecordingMeta
    index: pl.DataFrame
    batch: WindowBatch
    hist_frames: np.ndarray
    fut_frames: np.ndarray
    stride_frames: int
    dt_s: float
    models: list[str]
    pred_xy: np.ndarray
    pred_ctrl: np.ndarray
    pred_state: np.ndarray
    slot_ids: np.ndarray
    vehicles: pl.DataFrame
    mode_xy: np.ndarray | None = None
    mode_prob: np.ndarray | None = None
    attention: dict[str, np.ndarray] = field(default_factory=dict)
    config: VizConfig = field(default_factory=VizConfig)

    @property
    def track_ids(self) -> np.ndarray:
        return self.index[schema.TRACK_ID].to_numpy()

    @property
    def t0_frames(self) -> np.ndarray:
        return self.index[schema.T0_FRAME].to_numpy()

    @cached_property
    def fut_exists(self) -> np.ndarray:
        """(B, T_f) bool: the true future step exists (windows of the literature's protocol keep short
        futures, their missing steps masked; ``WindowBatch.fut_mask``)."""
        m = self.batch.fut_mask
        return np.ones(self.batch.fut_xy.shape[:2], bool) if m is None else m.numpy().astype(bool)

    @cached_property
    def fut_len(self) -> np.ndarray:
        """(B,) int64 steps of each window's true future up to its first missing one (at least 1)."""
        return np.cumprod(self.fut_exists, axis=1).sum(axis=1)

    @cached_property
    def truth_xy(self) -> np.ndarray:
        """(B, T_f, 2) float64 local m: the true future, NaN at missing steps (computed once; read-only)."""
        xy = self.batch.fut_xy.double().numpy().copy()
        xy[~self.fut_exists] = np.nan
        xy.flags.writeable = False
        return xy

    def to_source(self, xy_local: np.ndarray) -> np.ndarray:
        """Local points (B, ..., 2) of each window -> source-frame points (B, ..., 2)."""
        extra = xy_local.ndim - 2
        shp = (-1,) + (1,) * extra
        origin = np.stack([self.index[schema.ORIGIN_X_M].to_numpy(), self.index[schema.ORIGIN_Y_M].to_numpy()], -1)
        return local_to_source(
            xy_local,
            origin.reshape(origin.shape[0], *([1] * extra), 2),
            self.index[schema.ROT_RAD].to_numpy().reshape(shp),
            self.index[schema.Y_SIGN].to_numpy().reshape(shp),
        )


# ----------------------------------------------------------------------------------------------------
# Predictions and attention.
def attention_inputs(predictions: list[Path], explicit: list[Path], windows: Path,
                     cfg: VizConfig) -> list[tuple[Path, pl.DataFrame, dict]]:
    """Read the attention artifacts to show: the sidecar beside each predictions file (when present and
    ``cfg.sidecars``) and every explicit one, each once.

    A sidecar must belong to the predictions file beside it (its ``predictions`` hash), an explicit file to
    ``windows`` (its ``windows`` hash); one model may appear in one artifact only.
    """
    found: list[tuple[Path, Path | None]] = []  # (artifact, predictions file it must match)
    if cfg.sidecars:
        found += [(attn.sidecar_path(p), p) for p in predictions if attn.sidecar_path(p).is_file()]
    have = {a.resolve() for a, _ in found}
    found += [(Path(a), None) for a in explicit if Path(a).resolve() not in have]
    out, models, windows_hash = [], {}, None
    for path, pred in found:
        df, meta = attn.read_attention(path)
        if pred is not None and meta.get("predictions") != io.hash_file(pred):
            raise InputError(path, f"was not written with {pred} (a stale attention sidecar); re-run "
                                   "`xtrack predict` for it or remove the sidecar")
        if pred is None:
            windows_hash = windows_hash or io.hash_file(windows)
            if meta.get("windows") != windows_hash:
                raise InputError(path, f"was written for another windows file than {windows}")
        for m in df[schema.MODEL].unique().to_list():
            if m in models:
                raise InputError(path, f"attention of model {m!r} also comes from {models[m]}")
            models[m] = path
        out.append((path, df, meta))
    return out


def spread_rows(tracks: np.ndarray, maneuvers: np.ndarray, n: int, per_vehicle: int) -> np.ndarray:
    """Positions of ``n`` windows (of candidates in file order: track ids and maneuver labels (N,)) taken in
    turn from each maneuver class present (in ``schema.MANEUVERS`` order, then any other label), each
    class's windows in file order, skipping a vehicle once it has ``per_vehicle`` windows; returned in file
    order. Deterministic: the same windows give the same choice."""
    classes = [m for m in schema.MANEUVERS if m in set(maneuvers.tolist())]
    classes += sorted(set(maneuvers.tolist()) - set(classes))
    queues = [list(np.flatnonzero(maneuvers == c)) for c in classes]
    per: dict[int, int] = {}
    picked: list[int] = []
    while len(picked) < n and any(queues):
        for q in queues:
            while q:
                i = q.pop(0)
                if per.get(int(tracks[i]), 0) < per_vehicle:
                    per[int(tracks[i])] = per.get(int(tracks[i]), 0) + 1
                    picked.append(i)
                    break
            if len(picked) == n:
                break
    return np.sort(np.asarray(picked, dtype=np.int64))


def _select_windows(index: pl.DataFrame, shown: pl.DataFrame, cfg: VizConfig, path: Path) -> np.ndarray:
    """Row numbers of the windows to show: ``cfg.scenarios`` of one recording spread over its vehicles and
    maneuvers (:func:`spread_rows`), preferring windows with predictions or attention (``shown``: their
    keys)."""
    if index.height == 0:
        raise InputError(path, "windows file holds no windows")
    rec = cfg.recording
    recs = index[schema.RECORDING_ID].unique(maintain_order=True).to_list()
    if rec is None:
        # One recording per .rrd (track ids are only unique within a recording): the first that has
        # predictions, else the first in the file.
        prec = set(shown[schema.RECORDING_ID].unique().to_list()) if shown.height else set()
        rec = next((r for r in recs if r in prec), recs[0])
    elif rec not in recs:
        raise InputError(path, f"unknown recording id {rec!r} (the file has: {', '.join(map(str, recs[:10]))})")
    rows = index.with_row_index("_row").filter(pl.col(schema.RECORDING_ID) == rec)
    if shown.height:
        with_pred = rows.join(shown.unique(), on=KEYS, how="semi")
        rows = with_pred if with_pred.height else rows
    pick = spread_rows(rows[schema.TRACK_ID].to_numpy(), rows[schema.MANEUVER].to_numpy(), max(cfg.scenarios, 1),
                       max(cfg.per_vehicle, 1))
    return rows["_row"].to_numpy()[pick]


# ----------------------------------------------------------------------------------------------------
# Vehicles.
def _headings_by_diff(df: pl.DataFrame, fallback: str) -> pl.DataFrame:
    """Source heading from successive centres per vehicle; ``fallback`` column where it cannot move-derive."""
    dx = pl.col(schema.X_M).diff().over(schema.TRACK_ID)
    dy = pl.col(schema.Y_M).diff().over(schema.TRACK_ID)
    fwd_dx = -pl.col(schema.X_M).diff(-1).over(schema.TRACK_ID)
    fwd_dy = -pl.col(schema.Y_M).diff(-1).over(schema.TRACK_ID)
    # Backward difference, the forward one at each vehicle's first sample; fallback when (nearly) standing.
    ddx = pl.coalesce(dx, fwd_dx)
    ddy = pl.coalesce(dy, fwd_dy)
    moving = (ddx.pow(2) + ddy.pow(2)) > 1e-6
    return df.sort(schema.TRACK_ID, schema.FRAME).with_columns(
        pl.when(moving).then(pl.arctan2(ddy, ddx)).otherwise(pl.col(fallback)).alias(schema.HEADING_RAD)
    )


VEHICLE_COLUMNS: list[str] = [schema.TRACK_ID, schema.FRAME, schema.X_M, schema.Y_M, schema.HEADING_RAD,
                              schema.LENGTH_M, schema.WIDTH_M, schema.VEHICLE_CLASS]


def vehicles_from_windows(scene_index: pl.DataFrame, batch: WindowBatch, slot_ids: np.ndarray,
                          hist_frames: np.ndarray, fut_frames: np.ndarray, to_source,
                          cfg: VizConfig) -> pl.DataFrame:
    """Vehicles table from the windows: real (non-ghost) slots' history and the targets' true future.

    Returns TRACK_ID, FRAME, X_M, Y_M, HEADING_RAD (source, from successive centres), LENGTH_M, WIDTH_M
    (defaults), VEHICLE_CLASS ("other": windows carry no class), one row per (track, frame).
    """
    B, S, T_h, _ = batch.hist_traj.shape
    tid = slot_ids
    real = batch.slot_valid.numpy() & ~batch.slot_ghost.numpy() & (tid >= 0)  # (B, S)
    mask = batch.hist_mask.numpy() & real[:, :, None]  # (B, S, T_h)
    xy_src = to_source(batch.hist_traj[..., :2].double().numpy())  # (B, S, T_h, 2)
    rot = np.broadcast_to(scene_index[schema.ROT_RAD].to_numpy()[:, None, None], (B, S, T_h))
    hist = {
        schema.TRACK_ID: np.broadcast_to(tid[:, :, None], (B, S, T_h))[mask],
        schema.FRAME: np.broadcast_to(hist_frames[:, None, :], (B, S, T_h))[mask],
        schema.X_M: xy_src[..., 0][mask],
        schema.Y_M: xy_src[..., 1][mask],
        "_rot": rot[mask],
        _IS_TARGET: np.broadcast_to((np.arange(S) == 0)[None, :, None], (B, S, T_h))[mask],
    }
    fut_src = to_source(batch.fut_xy.double().numpy())  # (B, T_f, 2)
    T_f = fut_src.shape[1]
    ok = np.ones(B * T_f, bool) if batch.fut_mask is None else batch.fut_mask.numpy().reshape(-1)  # missing: none
    fut = {
        schema.TRACK_ID: np.repeat(tid[:, 0], T_f)[ok],
        schema.FRAME: fut_frames.reshape(-1)[ok],
        schema.X_M: fut_src[..., 0].reshape(-1)[ok],
        schema.Y_M: fut_src[..., 1].reshape(-1)[ok],
        "_rot": np.repeat(scene_index[schema.ROT_RAD].to_numpy(), T_f)[ok],
        _IS_TARGET: np.ones(B * T_f, dtype=bool)[ok],
    }
    df = pl.concat([pl.DataFrame(hist), pl.DataFrame(fut)]).unique([schema.TRACK_ID, schema.FRAME], keep="first",
                                                                  maintain_order=True)
    df = _headings_by_diff(df, "_rot").with_columns(
        pl.lit(cfg.default_length_m).alias(schema.LENGTH_M),
        pl.lit(cfg.default_width_m).alias(schema.WIDTH_M),
        pl.lit("other").alias(schema.VEHICLE_CLASS),
    )
    return df.select(VEHICLE_COLUMNS)


def vehicles_from_tracks(path: Path, recording_id: str, first_frame: int, last_frame: int, stride: int,
                         phase: int) -> pl.DataFrame:
    """All vehicles of ``recording_id`` in [first_frame, last_frame] from a tracks/derived table.

    Keeps frames with ``frame % stride == phase`` (the windows' sample grid) so the recording stays small.
    Heading: the derived ``heading_rad`` when present, else from successive centres (fallback
    ``driving_dir_rad``).
    """
    req = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME, schema.X_M, schema.Y_M, schema.LENGTH_M,
           schema.WIDTH_M, schema.VEHICLE_CLASS, schema.DRIVING_DIR_RAD]
    io.read_parquet(path, columns=[], required=req, what="tracks table")  # validates file + columns
    lf = pl.scan_parquet(path)
    names = lf.collect_schema().names()
    cols = req + ([schema.HEADING_RAD] if schema.HEADING_RAD in names else [])
    df = (
        lf.select(cols)
        .filter(pl.col(schema.RECORDING_ID) == recording_id)
        .filter(pl.col(schema.FRAME).is_between(first_frame, last_frame))
        .filter((pl.col(schema.FRAME) % stride) == phase)
        .collect()
    )
    if df.height == 0:
        raise InputError(path, f"no rows of recording {recording_id!r} in frames {first_frame}..{last_frame}")
    if schema.HEADING_RAD not in df.columns:
        df = _headings_by_diff(df, schema.DRIVING_DIR_RAD)
    return df.sort(schema.TRACK_ID, schema.FRAME).select(VEHICLE_COLUMNS)


# ----------------------------------------------------------------------------------------------------
def load_scene(windows: Path, predictions: list[Path], attention: list[Path] | None = None,
               tracks: Path | None = None, cfg: VizConfig = VizConfig()) -> Scene:
    """Read and cross-check the inputs; select ``cfg.scenarios`` windows of one recording.

    attention: attention artifacts given explicitly, besides the sidecars found beside ``predictions``.
    """
    windows, predictions = Path(windows), [Path(p) for p in predictions]
    batch, index, meta = load_windows(windows)
    preds, _ = read_predictions(predictions)
    check_known(index, preds, predictions, "predicted")
    atts = attention_inputs(predictions, [Path(a) for a in attention or []], windows, cfg)
    for path, df, _ in atts:
        check_known(index, df, [path], "attention")
    shown = pl.concat([preds.select(KEYS)] + [df.select(KEYS) for _, df, _ in atts])
    rows = _select_windows(index, shown, cfg, windows)
    recs = io.recordings(meta)
    rec_id = index[schema.RECORDING_ID][int(rows[0])]
    if rec_id not in recs:
        raise InputError(windows, f"metadata lacks recording {rec_id!r}")

    batch = batch.index(torch.from_numpy(np.array(rows, dtype=np.int64)))
    sub = index[rows.tolist()]
    slot_ids = np.asarray(sub[schema.SLOT_TRACK_ID].to_list(), dtype=np.int64).reshape(len(rows), -1)
    fut_frames = np.asarray(sub[schema.FUT_FRAMES].to_list(), dtype=np.int64).reshape(len(rows), -1)
    t0 = sub[schema.T0_FRAME].to_numpy()
    stride = int(fut_frames[0, 0] - t0[0])
    if stride <= 0:
        raise InputError(windows, "future frames do not follow t0")
    hist_frames = t0[:, None] - stride * np.arange(batch.t_hist - 1, -1, -1)[None, :]
    dt_s = float(meta.get("dt_s", batch.dt_s))

    models, pred_xy, pred_ctrl, pred_state = scatter_predictions(sub, preds, batch.t_fut)
    mode_xy, mode_prob = scatter_modes(sub, preds, models, batch.t_fut)
    att: dict[str, np.ndarray] = {}
    for _, df, ameta in atts:
        att |= scatter_attention(sub, df, ameta)
    if tracks is not None:
        vehicles = vehicles_from_tracks(Path(tracks), rec_id, int(hist_frames.min()), int(fut_frames.max()),
                                        stride, int(t0[0] % stride))
    else:
        vehicles = None
    scene = Scene(recording=recs[rec_id], index=sub, batch=batch, hist_frames=hist_frames, fut_frames=fut_frames,
                  stride_frames=stride, dt_s=dt_s, models=models, pred_xy=pred_xy, pred_ctrl=pred_ctrl,
                  pred_state=pred_state, slot_ids=slot_ids, vehicles=pl.DataFrame(), mode_xy=mode_xy,
                  mode_prob=mode_prob, attention=att, config=cfg)
    scene.vehicles = vehicles if vehicles is not None else vehicles_from_windows(
        sub, batch, slot_ids, hist_frames, fut_frames, scene.to_source, cfg)
    return scene
