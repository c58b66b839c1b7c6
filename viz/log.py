"""One ``log_*`` function per entity kind of a scene, each writing to an explicit ``rr.RecordingStream``.

Entity paths come from ``viz.entities``. Bulk data goes through ``send_columns`` (one call per entity, never
one ``log`` per frame and vehicle); styles that never change are logged once with ``static=True``. Every
function returns a count of what it logged. (The per-target Markdown notes: ``viz.notes``.)
"""

from __future__ import annotations

import numpy as np
import polars as pl
import rerun as rr

from xtrack.pipeline import schema
from xtrack.pipeline.palette import model_colors
from xtrack.viz import entities as ent
from xtrack.viz.geometry import (
    CLASS_COLORS,
    GT_COLOR,
    ROAD_COLOR,
    attention_colors,
    box_outlines,
    runs,
    show_schedule,
)
from xtrack.viz.kinematics import plot_ranges, rollouts
from xtrack.viz.scene import Scene

# Line widths in UI points (Rerun reads a negative radius as points, not metres): the per-target views
# frame 150-250 m of road, where any width in metres would be either invisible or a smear.
ROAD_PT = -0.75
VEHICLE_PT, TARGET_PT, TRAIL_PT = -1.0, -2.0, -0.75
PREDICTION_PT, GROUND_TRUTH_PT = -1.5, -2.0


def _time_columns(frames: np.ndarray, rate_hz: float) -> list:
    frames = np.asarray(frames, dtype=np.int64)
    return [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("time", duration=frames / rate_hz)]


def _flip(scene: Scene) -> float:
    """-1 when the display is mirrored (y-up source, see :func:`log_frame`), else +1."""
    return -1.0 if scene.recording.y_axis_up else 1.0


def log_frame(rec: rr.RecordingStream, y_axis_up: bool) -> None:
    """Rerun's 2D views draw y downwards; for y-up sources (NGSIM, CommonRoad, SUMO) mirror the display with
    a static scale (1, -1) on each world subtree, so the data itself stays in source coordinates."""
    if y_axis_up:
        for path in ent.WORLD_ROOTS:
            rec.log(path, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)


def log_road(rec: rr.RecordingStream, polylines: list) -> int:
    """Static lane polylines (source frame) at ``world/road``; returns how many were drawn."""
    strips = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polylines if len(p) >= 2]
    if strips:
        rec.log(ent.ROAD, rr.LineStrips2D(strips, colors=[ROAD_COLOR], radii=ROAD_PT, draw_order=0.0), static=True)
    return len(strips)


def log_vehicles(rec: rr.RecordingStream, vehicles: pl.DataFrame, rate_hz: float, stride: int,
                 trail_steps: int = 16, targets: set[int] | None = None) -> int:
    """Boxes and trails of every vehicle, one ``send_columns`` per entity; returns the number of vehicles.

    vehicles: sorted by (track, frame), columns as ``scene.vehicles_from_windows`` returns. A vehicle vanishes
    (empty row) one step after each run of consecutive samples.
    """
    if vehicles.height == 0:
        return 0
    v = vehicles.sort(schema.TRACK_ID, schema.FRAME)
    track, frame = v[schema.TRACK_ID].to_numpy(), v[schema.FRAME].to_numpy()
    xy = np.stack([v[schema.X_M].to_numpy(), v[schema.Y_M].to_numpy()], -1)
    boxes = box_outlines(xy, v[schema.HEADING_RAD].to_numpy(), v[schema.LENGTH_M].to_numpy(),
                         v[schema.WIDTH_M].to_numpy())  # (N, 5, 2)
    # Trails: the last trail_steps centres of the same vehicle (indices clipped at the vehicle's first row).
    n = len(track)
    first = np.r_[0, np.flatnonzero(track[1:] != track[:-1]) + 1]
    start_of = np.repeat(first, np.diff(np.r_[first, n]))
    idx = np.maximum(np.arange(n)[:, None] + np.arange(-trail_steps + 1, 1)[None, :], start_of[:, None])
    trails = xy[idx]  # (N, K, 2)
    ends, clear_at = runs(track, frame, stride)

    # Interleave a clear row (no strips) after each run end: rows = samples + clears, sorted per vehicle.
    row_frames = np.concatenate([frame, clear_at[ends]])
    row_track = np.concatenate([track, track[ends]])
    row_len = np.concatenate([np.ones(n, np.int64), np.zeros(int(ends.sum()), np.int64)])
    order = np.lexsort((row_frames, row_track))
    row_frames, row_track, row_len = row_frames[order], row_track[order], row_len[order]
    row_bounds = np.r_[0, np.flatnonzero(row_track[1:] != row_track[:-1]) + 1, len(row_track)]
    sample_bounds = np.r_[first, n]
    classes = v.group_by(schema.TRACK_ID, maintain_order=True).agg(pl.col(schema.VEHICLE_CLASS).first())
    cls = dict(zip(classes[schema.TRACK_ID].to_list(), classes[schema.VEHICLE_CLASS].to_list()))
    targets = targets or set()
    for i in range(len(first)):  # one entity per vehicle: a loop over entities, the data per entity is columnar
        tid = int(track[first[i]])
        a, b = sample_bounds[i], sample_bounds[i + 1]
        ra, rb = row_bounds[i], row_bounds[i + 1]
        path = ent.vehicle(tid)
        color = CLASS_COLORS.get(cls.get(tid, "other"), CLASS_COLORS["other"])
        radius = TARGET_PT if tid in targets else VEHICLE_PT
        rec.log(path, rr.LineStrips2D.from_fields(labels=[str(tid)], colors=[color], radii=[radius],
                                                  show_labels=True, draw_order=[3.0]), static=True)
        rec.log(f"{path}/trail", rr.LineStrips2D.from_fields(colors=[color], radii=[TRAIL_PT], draw_order=[2.0]),
                static=True)
        tcols = _time_columns(row_frames[ra:rb], rate_hz)
        rec.send_columns(path, indexes=tcols,
                         columns=rr.LineStrips2D.columns(strips=list(boxes[a:b])).partition(row_len[ra:rb]))
        rec.send_columns(f"{path}/trail", indexes=tcols,
                         columns=rr.LineStrips2D.columns(strips=list(trails[a:b])).partition(row_len[ra:rb]))
    return len(first)


def log_follow(rec: rr.RecordingStream, scene: Scene) -> int:
    """``world/follow/{id}``: each target's centre over time as a translation in displayed axes (mirrored like
    the world subtrees for y-up sources), the origin of the blueprint's per-target scene view, so that view
    moves with its target. Returns the number of targets."""
    targets = np.unique(scene.track_ids)
    v = scene.vehicles.filter(pl.col(schema.TRACK_ID).is_in(targets.tolist())).sort(schema.TRACK_ID, schema.FRAME)
    tid_col = v[schema.TRACK_ID].to_numpy()
    n = 0
    for tid in targets:
        sel = tid_col == tid
        if not sel.any():
            continue
        xyz = np.stack([v[schema.X_M].to_numpy()[sel], _flip(scene) * v[schema.Y_M].to_numpy()[sel],
                        np.zeros(int(sel.sum()))], -1)
        rec.send_columns(ent.follow(int(tid)), indexes=_time_columns(v[schema.FRAME].to_numpy()[sel],
                                                                     scene.recording.frame_rate_hz),
                         columns=rr.Transform3D.columns(translation=xyz))
        n += 1
    return n


def _send_overlay(rec: rr.RecordingStream, path: str, rows: np.ndarray, strips: list[list[np.ndarray]],
                  t0: np.ndarray, clear: np.ndarray, rate_hz: float, colors: list[np.ndarray] | None = None,
                  radii: list[np.ndarray] | None = None, labels: list[list[str]] | None = None) -> None:
    """Line strips of windows ``rows`` (strips[j]: the strips of rows[j]) shown from its t0 and cleared (an
    empty row) at ``clear`` where that is >= 0. colors[j] (n_j, 3 | 4) uint8 (RGB or RGBA) / radii[j] (n_j,)
    m / labels[j] (n_j strings): optional per-strip values."""
    has_clear = clear[rows] >= 0
    frames = np.concatenate([t0[rows], clear[rows][has_clear]])
    lens = np.concatenate([[len(s) for s in strips], np.zeros(int(has_clear.sum()))]).astype(np.int64)
    order = np.argsort(frames, kind="stable")
    starts = np.r_[0, np.cumsum(lens)[:-1]]
    pick = np.concatenate([np.arange(starts[i], starts[i] + lens[i]) for i in order]).astype(np.int64)
    flat = [s for ss in strips for s in ss]
    fields: dict = {"strips": [flat[k] for k in pick]}
    if colors is not None:
        width = colors[0].shape[-1] if colors else 3
        fields["colors"] = np.concatenate(colors + [np.zeros((0, width), np.uint8)])[pick]
    if radii is not None:
        fields["radii"] = np.concatenate(radii + [np.zeros(0)])[pick]
    if labels is not None:
        flat_labels = [x for ls in labels for x in ls]
        fields["labels"] = [flat_labels[k] for k in pick]
    rec.send_columns(path, indexes=_time_columns(frames[order], rate_hz),
                     columns=rr.LineStrips2D.columns(**fields).partition(lens[order]))


def _clear_frames(scene: Scene) -> np.ndarray:
    """Per window: the frame its overlays vanish at (one step after its horizon), or -1 (replaced)."""
    return show_schedule(scene.track_ids, scene.t0_frames, scene.fut_frames[:, -1] + scene.stride_frames)


def mode_style(color: tuple[int, int, int], prob: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(RGBA (n, 4) uint8, radius (n,) UI points, negative) of mode ``k``'s lines of probabilities prob (n,):
    the model's colour lightened by 0.12 k towards white (so the modes of one model can be told apart
    where they cross), opacity 0.35 + 0.65 p and width 0.75 + 2.25 p points (the likely modes stand out,
    the unlikely ones stay visible)."""
    p = np.clip(np.nan_to_num(prob), 0.0, 1.0)
    f = min(0.12 * k, 0.6)
    rgb = np.round((1 - f) * np.asarray(color, np.float64) + f * 255.0).astype(np.uint8)
    rgba = np.concatenate([np.broadcast_to(rgb, (len(p), 3)),
                           np.round(255 * (0.35 + 0.65 * p)).astype(np.uint8)[:, None]], 1)
    return rgba, -(0.75 + 2.25 * p)


def log_predictions(rec: rr.RecordingStream, scene: Scene) -> int:
    """Predicted and true futures per target, shown from t0; returns the number of entities logged.

    A multi-modal model's most likely mode is drawn at the model's entity, its other modes at
    ``.../{model}/mode{k}``; each line's opacity and width follow its probability (``mode_style``), its
    label gives the probability."""
    rate = scene.recording.frame_rate_hz
    colors = model_colors(scene.models)
    tids, t0, clear = scene.track_ids, scene.t0_frames, _clear_frames(scene)
    start = scene.to_source(scene.batch.init_state[:, None, :2].double().numpy())  # (B, 1, 2)
    gt = np.concatenate([start, scene.to_source(scene.batch.fut_xy.double().numpy())], axis=1)  # (B, T_f+1, 2)
    gt_len = 1 + scene.fut_len  # a short future's strip ends at its last existing step
    pred = [np.concatenate([start, scene.to_source(scene.pred_xy[m])], axis=1) for m in range(len(scene.models))]
    n_modes = mode_counts(scene)
    n = 0
    for tid in np.unique(tids):
        rows = np.flatnonzero(tids == tid)
        path = ent.prediction(tid, ent.GROUND_TRUTH)
        _send_overlay(rec, path, rows, [[gt[r, : gt_len[r]]] for r in rows], t0, clear, rate)
        rec.log(path, rr.LineStrips2D.from_fields(colors=[GT_COLOR], radii=[GROUND_TRUTH_PT], draw_order=[4.0]),
                static=True)
        n += 1
        for m, name in enumerate(scene.models):
            if n_modes[m] > 1:
                n += _log_modes(rec, scene, m, tid, rows, start, t0, clear, n_modes[m])
                continue
            ok = rows[np.isfinite(scene.pred_xy[m, rows]).all(axis=(1, 2))]
            if len(ok) == 0:
                continue
            path = ent.prediction(tid, name)
            _send_overlay(rec, path, ok, [[pred[m][r]] for r in ok], t0, clear, rate)
            rec.log(path, rr.LineStrips2D.from_fields(colors=[colors[name]], radii=[PREDICTION_PT], draw_order=[5.0],
                                                      labels=[name], show_labels=False), static=True)
            n += 1
    return n


def mode_counts(scene: Scene) -> list[int]:
    """Modes per model (1 for single-mode models and scenes without mode arrays)."""
    if scene.mode_prob is None:
        return [1] * len(scene.models)
    return [max(1, int(np.isfinite(scene.mode_prob[m]).any(0).sum())) for m in range(len(scene.models))]


def _log_modes(rec: rr.RecordingStream, scene: Scene, m: int, tid: int, rows: np.ndarray, start: np.ndarray,
               t0: np.ndarray, clear: np.ndarray, k_modes: int) -> int:
    """Every mode of model ``m`` for target ``tid`` (windows ``rows``); returns the entities logged."""
    name, rate, n = scene.models[m], scene.recording.frame_rate_hz, 0
    for k in range(k_modes):
        xy = scene.mode_xy[m, :, k]  # (B, T_f, 2)
        ok = rows[np.isfinite(xy[rows]).all(axis=(1, 2)) & np.isfinite(scene.mode_prob[m, rows, k])]
        if len(ok) == 0:
            continue
        p = scene.mode_prob[m, ok, k]
        rgba, radius = mode_style(model_colors(scene.models)[name], p, k)
        line = np.concatenate([start[ok], scene.to_source(xy)[ok]], axis=1)  # (n, T_f + 1, 2); to_source: all B
        what = name if k == 0 else f"{name} mode {k}"
        path = ent.prediction(tid, name) if k == 0 else ent.prediction_mode(tid, name, k)
        _send_overlay(rec, path, ok, [[line[j]] for j in range(len(ok))], t0, clear, rate,
                      colors=[rgba[j:j + 1] for j in range(len(ok))], radii=[radius[j:j + 1] for j in range(len(ok))],
                      labels=[[f"{what}: p={p[j]:.2f}"] for j in range(len(ok))])
        # labels (mode and probability) stay in the data, shown on hover: six of them on top of each other
        # at the lines' middle would hide the lines they name (the notes list the probabilities)
        rec.log(path, rr.LineStrips2D.from_fields(draw_order=[5.0 - 0.01 * k], show_labels=False), static=True)
        n += 1
    return n


def _last_valid_xy(scene: Scene) -> np.ndarray:
    """(B, S, 2) source position of each slot at its last valid history step (NaN where none)."""
    mask = scene.batch.hist_mask.numpy()  # (B, S, T_h)
    T_h = mask.shape[-1]
    last = T_h - 1 - np.argmax(mask[..., ::-1], axis=-1)  # (B, S)
    xy = scene.batch.hist_traj[..., :2].double().numpy()
    pick = np.take_along_axis(xy, last[..., None, None].repeat(2, -1), axis=2)[:, :, 0]  # (B, S, 2)
    pick[~mask.any(-1)] = np.nan
    return scene.to_source(pick)


def log_attention(rec: rr.RecordingStream, scene: Scene) -> int:
    """Attention lines (neighbour -> target at t0) and the weights as scalars, per model with attention;
    returns the number of (target, model) pairs drawn.

    Weights are the artifact's (they sum to 1 over the valid slots per layer and head). "mean" is the mean
    over the heads of the last layer, the one whose output feeds the decoder. Line width 0.5 + 2 w UI
    points, colour :func:`geometry.attention_colors` (magenta, opacity by weight); the self loop and ghost /
    empty slots get no line.
    """
    if not scene.attention:
        return 0
    rate = scene.recording.frame_rate_hz
    tids, t0, clear = scene.track_ids, scene.t0_frames, _clear_frames(scene)
    pos = _last_valid_xy(scene)  # (B, S, 2)
    drawn = (scene.batch.slot_valid.numpy() & ~scene.batch.slot_ghost.numpy() & np.isfinite(pos).all(-1)
             & (scene.slot_ids >= 0))
    drawn[:, 0] = False
    n = 0
    for model, a in scene.attention.items():  # a: (L, B, S, H)
        parts = [(ent.MEAN, a[-1].mean(axis=2))]
        parts += [(ent.head_name(li + 1, h), a[li, :, :, h]) for li in range(a.shape[0]) for h in range(a.shape[3])]
        has = np.isfinite(a).all(axis=(0, 2, 3))  # (B,) windows the artifact covers
        series = rr.SeriesLines(names=list(ent.SLOT_NAMES[: a.shape[2]]))
        for tid in np.unique(tids):
            rows = np.flatnonzero((tids == tid) & has)
            if len(rows) == 0:
                continue
            for part, w in parts:
                idx = [np.flatnonzero(drawn[r]) for r in rows]  # rows of one target: a handful of windows
                path = ent.attention_lines(tid, model, part)
                _send_overlay(rec, path, rows, [[np.stack([pos[r, s], pos[r, 0]]) for s in i] for r, i in zip(rows, idx)],
                              t0, clear, rate, colors=[attention_colors(w[r, i]) for r, i in zip(rows, idx)],
                              radii=[-(0.5 + 2.0 * np.clip(w[r, i], 0, 1)) for r, i in zip(rows, idx)])
                # under the predictions: the attention explains them, it must not hide them
                rec.log(path, rr.LineStrips2D.from_fields(draw_order=[3.5]), static=True)
                plot = ent.attention_plot(tid, model, part)
                rec.send_columns(plot, indexes=_time_columns(t0[rows], rate),
                                 columns=rr.Scalars.columns(scalars=w[rows]).partition(np.full(len(rows), w.shape[1])))
                rec.log(plot, series, static=True)
            n += 1
    return n


def log_rollouts(rec: rr.RecordingStream, scene: Scene) -> int:
    """Horizon time series per target under ``plots/{track_id}/{quantity}/{model}``; returns #series.

    Series are named by model only (the view's title names the quantity), colours as in the scene. Values
    beyond the target's plot range (``kinematics.plot_ranges``, which the blueprint gives its y-axis) are
    drawn on the range's edge and marked with a cross at ``.../{model}/beyond`` ("MODEL off-axis"),
    so an outlier shows without setting the axis."""
    rate = scene.recording.frame_rate_hz
    gt, pred = rollouts(scene)
    ranges = plot_ranges(scene)
    tids = scene.track_ids
    names = [ent.GROUND_TRUTH] + list(scene.models)
    colors = [GT_COLOR] + list(model_colors(scene.models).values())
    values = np.concatenate([gt[None], pred], axis=0)  # (1+M, B, T_f, 4)
    n = 0
    for tid in np.unique(tids):
        rows = np.flatnonzero(tids == tid)
        frames = scene.fut_frames[rows].reshape(-1)
        order = np.argsort(frames, kind="stable")
        for q, (qname, _) in enumerate(ent.QUANTITIES):
            lo, hi = ranges[int(tid)][q]
            for k, name in enumerate(names):
                y = values[k, rows, :, q].reshape(-1)[order]
                ok = np.isfinite(y)
                if not ok.any():
                    continue
                path = ent.series(tid, qname, name)
                f = frames[order][ok]
                shown = np.clip(y[ok], lo, hi)
                rec.send_columns(path, indexes=_time_columns(f, rate), columns=rr.Scalars.columns(scalars=shown))
                rec.log(path, rr.SeriesLines(colors=[colors[k]], names=[name]), static=True)
                out = shown != y[ok]
                if out.any():
                    rec.send_columns(f"{path}/{ent.BEYOND}", indexes=_time_columns(f[out], rate),
                                     columns=rr.Scalars.columns(scalars=shown[out]))
                    rec.log(f"{path}/{ent.BEYOND}", rr.SeriesPoints(colors=[colors[k]], markers=["cross"],
                                                                    marker_sizes=[4.0],
                                                                    names=[f"{name} off-axis"]), static=True)
                n += 1
    return n
