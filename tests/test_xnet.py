"""X-TRACK / X-TRAJ: shapes for every preset, loss by hand, determinism, overfitting, registry."""

from __future__ import annotations

from dataclasses import asdict, replace

import pytest
import torch

from xtrack.model import registry
from xtrack.model.base import TrajectoryModel
from xtrack.model.kinematic import rollout
from xtrack.model.xnet import PRESETS, XNetConfig, build, synthetic_batch
from xtrack.pipeline import schema


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(6, seed=11)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_shapes_every_preset(name, batch):
    torch.manual_seed(0)
    model = build(PRESETS[name])
    model.fit_normalization(batch)
    out = model(batch)
    assert out.xy.shape == (6, 25, 2)
    assert len(out.attention) == 2 and all(a.shape == (6, schema.N_SLOTS, 4) for a in out.attention)
    loss, parts = model.loss(out, batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    if PRESETS[name].kinematic:
        assert out.controls.shape == (6, 25, 2)
        assert (out.controls[..., 0].abs() <= schema.A_LON_MAX_MPS2).all()
        assert (out.controls[..., 1].abs() <= schema.YAW_RATE_MAX_RPS).all()
        # X-TRACK's positions are exactly the kinematic rollout of its own controls
        xy, _ = rollout(out.controls, batch.init_state, batch.dt_s)
        assert torch.allclose(out.xy, xy)
        single = {"mse_x", "mse_y", "mse_a_lon", "mse_yaw_rate", "loss"}
        assert set(parts) == (single if PRESETS[name].modes == 1 else {"reg", "nll", "cls", "loss"})
    else:
        assert out.controls is None
        assert set(parts) == {"mse_x", "mse_y", "loss"}


def test_preset_contents():
    assert PRESETS["x-track"].encoder == "slstm" and PRESETS["x-track"].decoder == "lstm"
    assert PRESETS["x-track"].kinematic and PRESETS["x-track"].features == "kin"
    assert not PRESETS["x-traj"].kinematic and PRESETS["x-traj"].features == "traj"
    assert PRESETS["x-traj"].alpha_dyn == 0.0 and PRESETS["x-track"].alpha_dyn == 0.1
    for enc in ("slstm", "lstm"):
        for dec in ("slstm", "lstm"):
            cfg = registry.preset(f"x-track-{enc}-{dec}")  # (x-track-slstm-lstm: the alias of x-track)
            assert (cfg.encoder, cfg.decoder, cfg.kinematic) == (enc, dec, True)
    assert PRESETS["x-track-rel"].features == "kin+rel"
    with pytest.raises(ValueError, match="encoder"):
        XNetConfig(encoder="gru")


def test_loss_by_hand(batch):
    model = build(PRESETS["x-track"])
    out = model(batch)
    xy = batch.fut_xy + torch.tensor([1.0, 2.0])  # errors: x 1 m, y 2 m everywhere
    ctrl = batch.fut_kin + torch.tensor([0.5, 0.1])
    out = replace(out, xy=xy, controls=ctrl)
    loss, parts = model.loss(out, batch)
    # 20 * 1 + 0.5 * 4 + 0.1 * (0.25 + 0.01)
    assert loss.item() == pytest.approx(22.026, rel=1e-5)
    assert parts["mse_y"] == pytest.approx(4.0, rel=1e-5)
    traj = build(PRESETS["x-traj"])
    loss_traj, _ = traj.loss(replace(out, controls=None), batch)
    assert loss_traj.item() == pytest.approx(22.0, rel=1e-5)


def _edited(batch, **tensors):
    out = batch.index(slice(None))
    for k, v in tensors.items():
        setattr(out, k, v)
    return out


def test_masked_slot_and_hist_mask_ignored(batch):
    """An invalid slot's features, or masked history samples, do not change the prediction; valid ones do."""
    torch.manual_seed(0)
    model = build(PRESETS["x-track-rel"])
    model.fit_normalization(batch)
    ref = model(batch).xy
    b, s = [int(v) for v in (~batch.slot_valid).nonzero()[0]]
    kin, traj = batch.hist_kin.clone(), batch.hist_traj.clone()
    kin[b, s] += 50.0
    traj[b, s] += 50.0
    assert torch.equal(model(_edited(batch, hist_kin=kin, hist_traj=traj)).xy, ref)
    mask = batch.hist_mask.clone()
    mask[0, 0, :3] = False
    kin_a, kin_b = batch.hist_kin.clone(), batch.hist_kin.clone()
    kin_a[0, 0, :3] = 7.0
    kin_b[0, 0, :3] = -3.0
    masked_a = model(_edited(batch, hist_mask=mask, hist_kin=kin_a)).xy
    assert torch.equal(masked_a, model(_edited(batch, hist_mask=mask, hist_kin=kin_b)).xy)
    assert not torch.allclose(model(_edited(batch, hist_kin=kin_a)).xy[0], ref[0])


def test_deterministic(batch):
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        model = build(PRESETS["x-track"])
        model.fit_normalization(batch)
        outs.append(model(batch).xy)
    assert torch.equal(outs[0], outs[1])
    torch.manual_seed(124)
    assert not torch.equal(build(PRESETS["x-track"])(batch).xy, outs[0])
    assert torch.equal(synthetic_batch(4, seed=3).fut_xy, synthetic_batch(4, seed=3).fut_xy)


def test_inference_path_matches_training_path(batch):
    """Under inference_mode the encoders and decoders take their no-grad paths (fused sLSTM, decoder loop);
    the prediction must not change."""
    torch.manual_seed(5)
    for name in ("x-track", "x-track-lstm-slstm"):
        model = build(PRESETS[name])
        model.fit_normalization(batch)
        ref = model(batch).xy
        with torch.inference_mode():
            fast = model(batch).xy
        assert (ref - fast).abs().max().item() < 1e-4


def test_overfit_x_track():
    """64 fixed synthetic windows: X-TRACK's loss falls by >= 90 % within 80 steps (how long that takes is
    the benchmarks' business, bench/model_speed.py, not a test's)."""
    batch = synthetic_batch(64, seed=5)
    torch.manual_seed(0)
    model = build(PRESETS["x-track"])
    model.fit_normalization(batch)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = last = None
    for _ in range(80):
        loss, parts = model.loss(model(batch), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = parts["loss"] if first is None else first
        last = parts["loss"]
        if last <= 0.05 * first:
            break
    assert last <= 0.1 * first, (first, last)


def test_registry_presets_and_round_trip():
    names = registry.preset_names()
    for name in PRESETS:
        assert name in names
    cfg = registry.preset("x-track-rel")
    assert cfg is PRESETS["x-track-rel"]
    assert registry.config_from_dict(asdict(cfg)) == cfg
    model = registry.build_model(cfg)
    assert isinstance(model, TrajectoryModel)
    with pytest.raises(ValueError, match="x-track"):
        registry.preset("x-trak")
    with pytest.raises(ValueError, match="arch"):
        registry.config_from_dict({"arch": "nope"})
    with pytest.raises(ValueError, match="unknown fields"):
        registry.config_from_dict({**asdict(cfg), "dropout": 0.5})


def test_state_dict_round_trip(batch):
    torch.manual_seed(0)
    model = build(PRESETS["x-track"])
    model.fit_normalization(batch)
    clone = registry.build_model(registry.config_from_dict(asdict(model.cfg)))
    clone.load_state_dict(model.state_dict())
    assert torch.equal(clone(batch).xy, model(batch).xy)
    assert torch.equal(clone.kin_std, model.kin_std)


def test_lstm_decoder_loop_equals_nn_lstm():
    from xtrack.model.base import REPEATED_LOOP_MIN_BATCH
    from xtrack.model.xnet import _LSTM

    torch.manual_seed(6)
    dec = _LSTM(12, 16)
    ctx = torch.randn(REPEATED_LOOP_MIN_BATCH, 1, 12)
    ref, ref_last = dec(ctx, steps=7)  # grad enabled: nn.LSTM
    with torch.no_grad():
        fast, fast_last = dec(ctx, steps=7)
    assert (ref - fast).abs().max().item() < 1e-5
    assert (ref_last - fast_last).abs().max().item() < 1e-5


def test_predict_batched_concatenates_attention_and_states_over_chunks(batch):
    from xtrack.model.training import predict_batched

    torch.manual_seed(7)
    model = build(PRESETS["x-track-lstm-lstm"])
    model.fit_normalization(batch)
    model.eval()
    with torch.inference_mode():
        whole = model(batch)
    chunked = predict_batched(model, batch, batch_size=4)  # 4 + 2
    assert torch.allclose(whole.xy, chunked.xy, atol=1e-6)
    assert torch.allclose(whole.controls, chunked.controls, atol=1e-6)
    assert len(chunked.attention) == 2 and chunked.attention[0].shape == (6, schema.N_SLOTS, 4)
    for a, b in zip(whole.attention, chunked.attention):
        assert torch.allclose(a, b, atol=1e-6)
    assert torch.allclose(whole.extra["states"], chunked.extra["states"], atol=1e-6)
    lean = predict_batched(model, batch, batch_size=4, details=False)
    assert lean.attention is None and lean.extra == {}
