"""The speed work must not change what the models compute: outputs and gradients of every preset whose
forward pass it touched, on fixed inputs and fixed weights, against figures recorded from the code before it
(commit d9c6c66, ``tests/data/model_reference/reference.pt``), and the shipped checkpoint's predictions.

The weights do not come from torch's initialisers (they may change between torch versions): every
parameter and buffer is filled from numpy's seeded generator (:func:`fill_weights`). The inputs are
``synthetic_batch`` windows. Recorded per preset:

* eval-mode outputs (xy, controls, attention; the controls and attention, not only positions dominated by
  the constant-velocity start, are what makes the comparison sensitive) of 12 windows together, of the first window alone (the
  batch-1 path) and xy and controls of every 5th of 160 windows (the large-batch inference paths: the fused sLSTM from 256 encoder
  rows, the decoder loop from 128 windows);
* the training loss of 12 windows in train mode (dropout off) and, per parameter, its gradient's norm,
  its projection on a fixed random direction and its first 8 entries.

Regenerate (only for a documented change of what a model computes) with the code to record from on the
path: ``python tests/test_model_equivalence.py tests/data/model_reference/reference.pt``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from xtrack.model.registry import build_model, preset
from xtrack.model.xnet import synthetic_batch

REF = Path(__file__).parent / "data" / "model_reference" / "reference.pt"
PRESETS = ("x-track", "x-traj", "x-track-lstm-lstm", "x-track-slstm-slstm", "x-track-lstm-slstm", "x-track-mm",
           "x-track-ctx", "x-track-ctx-slstm", "x-track-ctx-mm", "x-track-ctx-noint")
RTOL, ATOL = 1e-5, 1e-5


def fill_weights(model: nn.Module, seed: int = 0) -> None:
    """Every parameter from U(-a, a) with a = 1 / sqrt(fan-in) (the last dimension for matrices; 0.2 for
    vectors and biases), drawn by numpy in state-dict order; buffers keep their values (normalisation)."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for _, p in model.named_parameters():
            a = 1.0 / np.sqrt(p.shape[-1]) if p.ndim >= 2 else 0.2
            p.copy_(torch.from_numpy(rng.uniform(-a, a, size=tuple(p.shape)).astype(np.float32)))


def _model(name: str) -> nn.Module:
    model = build_model(preset(name))
    fill_weights(model)
    model.fit_normalization(synthetic_batch(64, seed=11))
    return model


def _outputs(out) -> dict[str, torch.Tensor]:
    got = {"xy": out.xy}
    if out.controls is not None:
        got["controls"] = out.controls
    for k, a in enumerate(out.attention or []):
        got[f"attention{k}"] = a
    return {k: v.detach().clone() for k, v in got.items()}


def record(name: str) -> dict[str, torch.Tensor]:
    """Every recorded figure of preset ``name`` (see the module docstring)."""
    model = _model(name)
    small, big = synthetic_batch(12, seed=21), synthetic_batch(160, seed=22)
    rec: dict[str, torch.Tensor] = {}
    model.eval()
    with torch.inference_mode():
        rec |= {f"eval12.{k}": v for k, v in _outputs(model(small)).items()}
        rec |= {f"eval1.{k}": v for k, v in _outputs(model(small.index(slice(0, 1)))).items()}
        rec |= {f"eval160.{k}": v[::5] for k, v in _outputs(model(big)).items() if k in ("xy", "controls")}
    model.train()
    for m in model.modules():
        if isinstance(m, nn.Dropout):
            m.eval()
    loss = model.loss(model(small), small)[0]
    loss.backward()
    rec["train.loss"] = loss.detach().reshape(1)
    rng = np.random.default_rng(1)
    for pname, p in model.named_parameters():
        g = p.grad if p.grad is not None else torch.zeros_like(p)
        direction = torch.from_numpy(rng.standard_normal(p.numel()).astype(np.float64))
        rec[f"grad.{pname}"] = torch.cat([g.double().norm().reshape(1), (g.double().flatten() @ direction).reshape(1),
                                          g.double().flatten()[:8]])
    return rec


def _compare(got: dict, ref: dict, name: str) -> None:
    assert set(got) == set(ref), f"{name}: recorded figures differ: {sorted(set(got) ^ set(ref))}"
    # a gradient that is zero in exact arithmetic (e.g. of a bias every attention logit of a query shares)
    # is float rounding noise: gradients are compared to the scale of their own and of the whole gradient
    total = sum(float(v[0]) ** 2 for k, v in ref.items() if k.startswith("grad.")) ** 0.5
    for key, want in ref.items():
        have = got[key]
        if key.startswith("grad."):
            atol = 1e-5 * float(want[0]) + 1e-6 * total
            torch.testing.assert_close(have, want, rtol=1e-4, atol=atol, msg=f"{name} {key}")
        else:
            torch.testing.assert_close(have, want, rtol=RTOL, atol=ATOL, msg=f"{name} {key}")


@pytest.fixture(scope="module")
def reference() -> dict:
    return torch.load(REF, weights_only=True)


@pytest.mark.parametrize("name", PRESETS)
def test_preset_computes_what_it_computed_before_the_speed_work(name, reference):
    torch.manual_seed(0)
    _compare(record(name), reference[name], name)


@pytest.mark.parametrize("name", ["x-track", "x-track-ctx"])
def test_training_from_a_seed_is_bit_identical(name):
    """The hand-written backward passes, fused kernels and the fused optimiser keep training deterministic:
    two runs of 6 optimiser steps (the preset's recipe optimiser, dropout on) give identical weights."""
    from xtrack.model.registry import recipe
    from xtrack.model.training import make_optimizer, train_step

    r = recipe(name)
    runs = []
    for _ in range(2):
        torch.manual_seed(3)
        model = build_model(preset(name))
        batch = synthetic_batch(24, seed=4)
        model.fit_normalization(batch)
        opt = make_optimizer(model, r.optimizer, r.lr, r.weight_decay)
        params = [p for p in model.parameters() if p.requires_grad]
        model.train()
        for k in range(6):
            train_step(model, opt, batch.index(slice(4 * k, 4 * k + 16)), params, r.grad_clip)
        runs.append(torch.cat([p.detach().flatten() for p in model.parameters()]))
    assert torch.equal(runs[0], runs[1])


def test_shipped_checkpoint_predicts_what_it_predicted_before(reference):
    from xtrack.pipeline.checkpoint import load_model

    model = load_model("pretrained").eval()
    batch = synthetic_batch(40, seed=23)
    with torch.inference_mode():
        xy = model(batch).xy
        xy1 = model(batch.index(slice(0, 1))).xy
    torch.testing.assert_close(xy, reference["pretrained"]["xy"], rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(xy1, reference["pretrained"]["xy1"], rtol=RTOL, atol=ATOL)


def main(out: str) -> None:
    from xtrack.pipeline.checkpoint import load_model

    torch.manual_seed(0)
    ref = {name: record(name) for name in PRESETS}
    model = load_model("pretrained").eval()
    batch = synthetic_batch(40, seed=23)
    with torch.inference_mode():
        ref["pretrained"] = {"xy": model(batch).xy.clone(), "xy1": model(batch.index(slice(0, 1))).xy.clone()}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(ref, out)
    print(f"{out}: {len(PRESETS)} presets + pretrained")


if __name__ == "__main__":
    main(sys.argv[1])
