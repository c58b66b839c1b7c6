"""Write a :class:`~xtrack.viz.scene.Scene` to one ``.rrd``: one explicit ``rr.RecordingStream`` (never the
global stream), the default blueprint built in code, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from xtrack.pipeline import io
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.palette import FIXED
from xtrack.viz import log, notes
from xtrack.viz.blueprint import build_blueprint
from xtrack.viz.config import VizConfig
from xtrack.viz.geometry import fit_box
from xtrack.viz.kinematics import plot_ranges
from xtrack.viz.scene import Scene


def _follow_bounds(scene: Scene, tids: list[int]) -> dict:
    """Per target the visible part of its scene view (``geometry.fit_box``) around it at its first window's
    t0: its whole history and true 5 s future, widened for the predictions, in displayed axes relative to
    the target (the origin of its view, ``log.log_follow``)."""
    flip = np.array([1.0, -1.0 if scene.recording.y_axis_up else 1.0])
    b = scene.batch
    t0 = scene.to_source(b.init_state[:, None, :2].double().numpy())  # (B, 1, 2)
    hist = scene.to_source(b.hist_traj[:, 0, :, :2].double().numpy())  # (B, T_h, 2) the target's history
    hist[~b.hist_mask[:, 0].numpy()] = np.nan
    fut = scene.to_source(scene.truth_xy)  # (B, T_f, 2), NaN at missing steps
    preds = np.stack([scene.to_source(scene.pred_xy[m]) for m in range(len(scene.models))], 1) if scene.models \
        else np.full((len(t0), 0, 1, 2), np.nan)  # (B, M, T_f, 2)
    first: dict[int, int] = {}
    for i, t in enumerate(scene.track_ids.tolist()):
        first.setdefault(int(t), i)
    out = {}
    for t in tids:
        i = first[t]
        core = (np.concatenate([hist[i], fut[i]]) - t0[i]) * flip
        out[t] = fit_box(core, (preds[i].reshape(-1, 2) - t0[i]) * flip)
    return out


def written_by_xtrack(path: Path, application_id: str = VizConfig.application_id) -> bool:
    """True when ``path`` is an .rrd whose recordings were logged under xtrack's application id."""
    from rerun.chunk import RrdReader

    try:
        stores = RrdReader(str(path)).recordings()
    except Exception:  # rerun raises RuntimeError and others for foreign or damaged files
        return False
    return bool(stores) and all(s.application_id == application_id for s in stores)


def check_out(out: str | Path, inputs=()) -> Path:
    """The .rrd output path check (``io.check_output``): ends in .rrd; absent, or a recording xtrack wrote."""
    out = io.check_output(out, "viz", "Rerun recording (.rrd)", inputs=inputs, written_by=written_by_xtrack)
    if out.suffix != ".rrd":
        raise InputError(out, "--out must end in .rrd")
    return out


def write_recording(scene: Scene, out: Path, recording_id: str | None = None) -> dict:
    """Write the whole scene to ``out`` (.rrd) atomically; returns counts of what was logged."""
    out = Path(out)
    check_out(out)
    tids = [int(t) for t in np.unique(scene.track_ids)]
    # The attention the default views show: the first of the README's models that has some (the recommended
    # one leads that list), else the first by name.
    shown_att = next((m for m in FIXED if m in scene.attention), next(iter(sorted(scene.attention)), None))
    horizons = {t: (int(scene.t0_frames[scene.track_ids == t].min()), int(scene.fut_frames[scene.track_ids == t].max()))
                for t in tids}
    bp = build_blueprint(tids, attention_model=shown_att, follow_bounds=_follow_bounds(scene, tids),
                         plot_ranges=plot_ranges(scene), horizons=horizons)
    rid = recording_id or f"xtrack-{scene.recording.recording_id}-{int(scene.t0_frames[0])}"
    with io.atomic_path(out) as tmp:
        # Same inputs, same content: no wall-clock in the recording (rerun's log_time / log_tick timelines
        # and the start-time property are left out; the name is sent explicitly). The chunk and row ids
        # rerun 0.41 generates from the clock (TUIDs) still differ between runs: it offers no way to fix them.
        rec = rr.RecordingStream(scene.config.application_id, recording_id=rid, send_properties=False)
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        try:
            rec.save(tmp, default_blueprint=bp)
            rec.send_recording_name(rid)
            log.log_frame(rec, scene.recording.y_axis_up)
            counts = {
                "road_polylines": log.log_road(rec, scene.recording.lane_geometry.get("polylines", [])),
                "vehicles": log.log_vehicles(rec, scene.vehicles, scene.recording.frame_rate_hz,
                                             scene.stride_frames, scene.config.trail_steps, set(tids)),
                "followed_targets": log.log_follow(rec, scene),
                "prediction_entities": log.log_predictions(rec, scene),
                "attention_targets": log.log_attention(rec, scene),
                "series": log.log_rollouts(rec, scene),
                "notes": notes.log_notes(rec, scene),
                "windows": scene.index.height,
                "models": list(scene.models),
                "attention_models": sorted(scene.attention),
            }
            rec.flush()
        finally:
            rec.disconnect()
    return counts
