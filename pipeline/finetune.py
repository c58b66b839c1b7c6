"""Fine-tuning with other heads: a model that differs from a checkpoint's only in its heads (``--modes`` /
``--mode-kind``, the multi-modal presets) starts from the checkpoint's encoder, interaction, decoder and input
normalisation, with heads of its own initialisation (``pipeline.train`` decides when)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import torch

from xtrack.pipeline.checkpoint import Checkpoint
from xtrack.pipeline.errors import InputError

#: model-config fields that only shape a model's heads: a checkpoint that differs from a model in these
#: alone initialises the rest of it (:func:`shared_init`)
HEAD_FIELDS = ("modes", "mode_kind")
#: parameter-name prefixes of those heads (``XTrackCtx.head``: the control head, K times wider with K modes;
#: ``mode_head``: the mode probabilities and scales)
HEAD_PREFIXES = ("head.", "mode_head.")


def heads_differ_only(model_cfg, src_cfg: dict) -> bool:
    """Whether model config ``model_cfg`` equals the checkpoint's (``src_cfg``, asdict) but for
    :data:`HEAD_FIELDS` (and differs in one of them)."""
    from xtrack.model.registry import config_from_dict

    mine = json.loads(json.dumps(asdict(model_cfg)))
    try:  # the checkpoint's config as its model sees it: fields added since it was saved take their defaults
        src_cfg = json.loads(json.dumps(asdict(config_from_dict(dict(src_cfg)))))
    except (KeyError, ValueError, TypeError):
        return False
    if set(mine) != set(src_cfg) or not any(f in mine for f in HEAD_FIELDS):
        return False
    return all(mine[k] == src_cfg[k] for k in mine if k not in HEAD_FIELDS) and \
        any(mine[f] != src_cfg[f] for f in HEAD_FIELDS if f in mine)


def shared_init(model: torch.nn.Module, ck: Checkpoint, path: str | Path = "checkpoint") -> list[str]:
    """Copy every tensor of checkpoint ``ck`` into ``model`` except its heads (:data:`HEAD_PREFIXES`),
    which keep the model's own initialisation; returns the names left so. The rest (encoder, interaction,
    decoder, input normalisation) must fit exactly (InputError otherwise)."""
    own = model.state_dict()
    src = ck.state_dict
    body = {k for k in own if not k.startswith(HEAD_PREFIXES)}
    missing = sorted(k for k in body if k not in src or src[k].shape != own[k].shape)
    if missing:
        raise InputError(path, f"checkpoint weights do not fit the model apart from its heads ({len(missing)} "
                               f"tensors, first: {missing[0]})")
    model.load_state_dict({**own, **{k: src[k] for k in body}})
    return sorted(set(own) - body)
