"""The ``predict`` stage: a trained run (its best.pt) or a physics baseline over windows.parquet.

Output: the predictions artifact (``pipeline.predictions``: its columns, row order and metadata), modes
most likely first. Single-mode models write mode 0 with probability 1; a multi-modal
model (``ModelOutput.modes``) writes its K modes with their probabilities, each mode's controls, rollout
states and Laplace scales, and the maneuver of maneuver-conditioned modes.
``x_m, y_m`` are in the recording's source frame (``pipeline.frames.local_to_source`` with the window's
origin, rot_rad, y_sign); ``x_local_m, y_local_m`` are the model's local output. Optional columns
(``schema.PREDICTIONS_OPTIONAL``): ``a_lon_mps2, yaw_rate_rps`` for models that output controls (X-TRACK and
the physics baselines), and ``speed_mps, heading_local_rad``, the kinematic layer's rollout state, for models
whose positions are that rollout (X-TRACK: ``ModelOutput.extra["states"]``). The physics baselines write no
states: their positions are closed-form CTRA (exact integral, a decelerating vehicle stops and stays), which
the kinematic layer's step-wise rollout of their controls does not reproduce once a vehicle stops, so states
rolled out from those controls would describe another trajectory than the one written.

Models that return attention also get the sidecar ``<out without .parquet>.attention.parquet``
(``pipeline.attention``), from the same single pass of the model. Both output paths are checked before any
work: each may only be absent or hold this stage's own earlier artifact. A sidecar left beside ``out`` by an
earlier run whose model had attention is removed when the new model has none (it would describe the
predictions just replaced).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import polars as pl

from xtrack.model.base import ModelOutput, TrajectoryModel
from xtrack.model.physics import PhysicsBaseline
from xtrack.model.training import predict_batched, resolve_device, set_cuda_math
from xtrack.pipeline import attention as attn
from xtrack.pipeline import io
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.predict_config import PRED_SPLITS, PredictConfig
from xtrack.pipeline.predictions import (
    STAGE,
    ModeColumns,
    check_predictions_output,
    predictions_frame,
    write_predictions,
)


def resolve_model(source: str) -> tuple[TrajectoryModel, str, dict, tuple[dict, Path] | None]:
    """(model, default name, provenance, (checkpoint, its path) or None) for a physics baseline name or a run
    reference (a run directory, a ``.pt`` checkpoint or ``pretrained``), as ``pipeline.catalogue.resolve``
    names it."""
    from xtrack.model import registry
    from xtrack.pipeline.catalogue import predictable, resolve
    from xtrack.pipeline.checkpoint import load_checkpoint, model_from_checkpoint

    ref = resolve(source)
    if ref.kind == registry.BASELINE:
        return PhysicsBaseline(ref.name), ref.name, {"baseline": ref.name}, None
    if ref.kind == registry.PRESET:
        raise InputError(source, f"a model preset, not a trained run: {predictable()}")
    ck_path = ref.checkpoint
    ck = load_checkpoint(ck_path)
    model = model_from_checkpoint(ck, ck_path)
    p = Path(source)
    cap = _time_cap(p) if ref.kind != registry.SHIPPED and p.is_dir() else None
    return (model, ref.name, {"run": str(source), "checkpoint": io.hash_file(ck_path), "epoch": int(ck.get("epoch", 0)),
                              **({"time_cap": cap} if cap else {})}, (ck, ck_path))


def _time_cap(run_dir: Path) -> dict | None:
    """The run's ``time_cap`` record (``pipeline.train``: the wall-clock cap ended its training), or None.
    Carried into the predictions' metadata so that ``evaluate`` marks the model's rows."""
    import json

    from xtrack.pipeline.train import CONFIG_FILE

    try:
        return json.loads((run_dir / CONFIG_FILE).read_text()).get("time_cap")
    except (OSError, ValueError, AttributeError):
        return None


def _arrays(out: ModelOutput) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, ModeColumns | None]:
    """(xy, controls, states, mode columns) to write: (N, T_f, 2) arrays and None for a single-mode model,
    (N, K, T_f, 2) sorted most likely first and their ModeColumns for a multi-modal one. States only
    where the positions are their rollout (with controls)."""
    if out.modes is None:
        controls = None if out.controls is None else out.controls.numpy()
        states = out.extra.get("states") if controls is not None else None
        return out.xy.numpy(), controls, None if states is None else states.double().numpy(), None
    m = out.modes.by_probability()

    def arr(t, dtype=None):
        return None if t is None else (t.numpy() if dtype is None else t.numpy().astype(dtype))

    controls = arr(m.controls)
    states = arr(m.states, np.float64) if controls is not None else None
    prob = arr(m.prob, np.float64)
    prob = prob / prob.sum(1, keepdims=True)  # float32 softmax sums to 1 within ~1e-7; written exactly
    cols = ModeColumns(prob=prob, scale=arr(m.scale, np.float64), lateral=arr(m.lateral),
                       braking=arr(m.braking))
    return m.xy.numpy(), controls, states, cols


def predict(windows: str | Path, out: str | Path, cfg: PredictConfig) -> pl.DataFrame:
    """Predict every window of ``cfg.split`` and write ``out`` (and the attention sidecar) atomically.
    Returns the predictions table written."""
    from xtrack.pipeline.windows import load_windows

    windows, out = Path(windows), Path(out)
    if cfg.split not in PRED_SPLITS:
        raise InputError("--split", f"unknown split {cfg.split!r}; expected one of {', '.join(PRED_SPLITS)}")
    att_out = attn.sidecar_path(out)
    from xtrack.model.registry import PRETRAINED
    from xtrack.pipeline.checkpoint import BEST

    src = Path(cfg.source)
    inputs = [windows, src, *([src / BEST] if src.is_dir() else [])]
    check_predictions_output(out, inputs=inputs)
    io.check_output(att_out, attn.STAGE, "attention artifact", inputs=inputs)
    model, default_name, provenance, trained = resolve_model(cfg.source)
    if "run" in provenance and cfg.source != PRETRAINED:
        # the run's name, not its path: with the checkpoint's content hash beside it that identifies the
        # model, and the bytes do not depend on where the files lie (a copied or moved workdir keeps every
        # downstream content hash, so `xtrack run` skips)
        provenance["run"] = Path(cfg.source).name
    name = cfg.name or default_name
    try:
        device = resolve_device(cfg.device)
    except ValueError as e:
        raise InputError("--device", str(e)) from None
    batch, index, meta = load_windows(windows, None if cfg.split == "all" else cfg.split)
    if trained is not None:  # a learned model: the windows must be cut like the ones it was trained on
        from xtrack.pipeline.checkpoint import check_geometry

        check_geometry(*trained, meta, windows)
    if batch.batch_size == 0:
        raise InputError(windows, f"no windows in split {cfg.split!r}")
    model.to(device)
    set_cuda_math("fp32")  # IEEE float32 on GPUs too: predictions agree with the CPU's to float32 rounding
    out_t = predict_batched(model, batch, device, cfg.batch_size)
    xy, controls, states, mode_cols = _arrays(out_t)
    if not np.isfinite(xy).all():
        raise InputError(cfg.source, "model produced NaN or inf predictions")
    if mode_cols is not None and not (np.isfinite(mode_cols.prob).all() and (mode_cols.prob >= 0).all()):
        raise InputError(cfg.source, "model produced NaN, inf or negative mode probabilities")
    dt_s = float(meta.get("dt_s", batch.dt_s))
    df = predictions_frame(index, xy, controls, dt_s, name, states, mode_cols)
    windows_hash = io.hash_file(windows)
    pmeta = {"stage": STAGE, "model": name, "windows": windows_hash, "split": cfg.split,
             "source": provenance, "t_fut": batch.t_fut, "dt_s": dt_s,
             "recordings": meta.get("recordings", {})}
    att = None
    if out_t.attention:
        att = [a.double().numpy() for a in out_t.attention]
        if not all(np.isfinite(a).all() for a in att):
            raise InputError(cfg.source, "model produced NaN or inf attention weights")
        io.check_name_length(att_out)  # before the predictions are written: both or neither
    write_predictions(df, out, pmeta)
    if att is not None:
        table = attn.attention_frame(index, att, batch.slot_valid.numpy(), name)
        attn.write_attention(table, att_out, name, windows_hash, io.hash_file(out), len(att), att[0].shape[-1])
    elif os.path.lexists(att_out):  # (lexists: False, not an error, for a name too long to exist)
        att_out.unlink()  # checked above: our own sidecar, of the predictions just replaced
    return df
