"""Write a :class:`~xtrack.viz.scene.Scene` to one ``.rrd``: one explicit ``rr.RecordingStream`` (never the
global stream), the default blueprint built in code, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.viz import log
from xtrack.viz.blueprint import build_blueprint
from xtrack.viz.geometry import view_box
from xtrack.viz.scene import Scene, VizConfig


def _follow_bounds(scene: Scene, tids: list[int]) -> dict:
    """Per target the view box around it (``geometry.view_box`` along its first window's road direction)."""
    rot: dict[int, float] = {}
    for t, r in zip(scene.track_ids.tolist(), scene.index[schema.ROT_RAD].to_list()):
        rot.setdefault(int(t), float(r))
    return {t: view_box(rot[t], scene.recording.y_axis_up) for t in tids}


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
    # The attention the default views show: the first model (sorted) that has some.
    shown_att = next(iter(sorted(scene.attention)), None)
    bp = build_blueprint(tids, attention_model=shown_att, follow_bounds=_follow_bounds(scene, tids))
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
                "notes": log.log_notes(rec, scene),
                "windows": scene.index.height,
                "models": list(scene.models),
                "attention_models": sorted(scene.attention),
            }
            rec.flush()
        finally:
            rec.disconnect()
    return counts
