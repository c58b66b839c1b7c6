"""The predict stage's config (kept apart from ``pipeline.predict`` so the CLI reads its choices and defaults
without importing torch)."""

from __future__ import annotations

from dataclasses import dataclass

from xtrack.model.config_fields import field_of, setting
from xtrack.model.constants import INFERENCE_BATCH
from xtrack.pipeline import schema
from xtrack.pipeline.train_config import TrainConfig

#: what ``predict --split`` takes: one split of the windows, or all of them
PRED_SPLITS: tuple[str, ...] = (*schema.SPLITS, "all")
# where predict computes is where training does: the same setting (default, help, choices)
_DEVICE = field_of(TrainConfig, "device")


@dataclass(frozen=True)
class PredictConfig:
    """source: run directory or baseline name. split: train | val | test | all. name: value of the model
    column (default: run directory name or baseline name). device: auto | cpu | cuda (auto: the same bytes as
    cpu on a machine without a GPU). batch_size: windows per forward pass (memory only)."""

    source: str
    # help and choices are the command line's too (``cli.options``)
    split: str = setting("test", "split to predict", choices=PRED_SPLITS)
    name: str | None = setting(None, "model name in the output", unset="run / baseline")
    device: str = setting(_DEVICE.default, **_DEVICE.metadata)
    batch_size: int = INFERENCE_BATCH
