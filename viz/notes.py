"""The per-target Markdown notes of a scene (``world/notes/<track>``, one document per window at its t0):
scenario, maneuver, per-model errors, mode probabilities and attention weights."""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from xtrack.pipeline import schema
from xtrack.viz import entities as ent
from xtrack.viz.log import mode_counts
from xtrack.viz.scene import Scene


def errors_m(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Per model and window ADE and FDE (M, B) in metres over the existing future steps, FDE at the last of
    them (NaN where a model has no prediction)."""
    d = np.hypot(*(scene.pred_xy - scene.truth_xy[None]).transpose(3, 0, 1, 2))  # (M, B, T_f)
    ex = scene.fut_exists
    last = ex.shape[1] - 1 - np.argmax(ex[:, ::-1], axis=1)  # (B,) the last existing step
    ade = np.where(ex[None], d, 0.0).sum(-1) / ex.sum(-1)[None]
    return ade, d[:, np.arange(d.shape[1]), last]


def _attention_table(scene: Scene, i: int) -> list[str]:
    """Markdown lines: per attention model, window i's weight on each valid slot (mean over the last
    layer's heads, as drawn in the scene)."""
    valid, ghost = scene.batch.slot_valid[i].numpy(), scene.batch.slot_ghost[i].numpy()
    lines = []
    for model, a in scene.attention.items():
        w = a[-1, i].mean(axis=-1)  # (S,)
        if not np.isfinite(w).all():
            continue
        lines += ["", f"**Attention of {model}** (mean over the last layer's heads)", "",
                  "| slot | track | weight |", "|---|---:|---:|"]
        for s in np.flatnonzero(valid):
            who = "ghost" if ghost[s] else (str(scene.slot_ids[i, s]) if scene.slot_ids[i, s] >= 0 else "none")
            lines.append(f"| {ent.SLOT_NAMES[s]} | {who} | {w[s]:.3f} |")
    return lines


def _modes_lines(scene: Scene, i: int, n_modes: list[int]) -> list[str]:
    """Markdown lines: per multi-modal model, window i's mode probabilities and its best-of-K errors."""
    lines = []
    for m, name in enumerate(scene.models):
        p = scene.mode_prob[m, i, : n_modes[m]] if n_modes[m] > 1 else None
        if p is None or not np.isfinite(p).all():
            continue
        ex = scene.fut_exists[i]
        d = np.hypot(*(scene.mode_xy[m, i, : n_modes[m]] - scene.truth_xy[i]).transpose(2, 0, 1))[:, ex]
        lines += ["", f"**Modes of {name}** (p, most likely first): " + ", ".join(f"{v:.2f}" for v in p)
                  + f"; minADE {d.mean(-1).min():.2f} m, minFDE {d[:, -1].min():.2f} m"]
    return lines


def log_notes(rec: rr.RecordingStream, scene: Scene) -> int:
    """Markdown per target at each of its t0: scenario, maneuver, per-model ADE/FDE, the mode probabilities
    of multi-modal models and the attention."""
    rate = scene.recording.frame_rate_hz
    ade, fde = errors_m(scene)
    n_modes = mode_counts(scene)
    idx = scene.index
    for i in range(idx.height):  # one document per window (N <= --scenarios)
        r = idx.row(i, named=True)
        lines = [
            f"## Track {r[schema.TRACK_ID]} — scenario {r[schema.SCENARIO_ID]}",
            f"recording `{r[schema.RECORDING_ID]}`, t0 frame {r[schema.T0_FRAME]}, split {r[schema.SPLIT]}",
            "", f"**Maneuver:** {r[schema.MANEUVER]}", "", "| model | ADE [m] | FDE [m] |", "|---|---:|---:|",
        ]
        lines += [f"| {m} | {ade[k, i]:.2f} | {fde[k, i]:.2f} |" for k, m in enumerate(scene.models)
                  if math.isfinite(ade[k, i])]
        lines += _modes_lines(scene, i, n_modes)
        lines += _attention_table(scene, i)
        rec.set_time("frame", sequence=int(r[schema.T0_FRAME]))
        rec.set_time("time", duration=int(r[schema.T0_FRAME]) / rate)
        rec.log(ent.note(r[schema.TRACK_ID]), rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))
    rec.reset_time()
    return idx.height
