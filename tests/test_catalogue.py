"""The model catalogue (``model.registry``) and its one resolver (``pipeline.catalogue.resolve``).

Adding a model is one module and one registration line; a misspelt line is an error; the physics baselines
and the shipped model are entries; an old name still loads; and checkpoints written before the catalogue (the
shipped one and ``tests/data/checkpoint_d9c6c66/``) predict what they predicted.
"""

from __future__ import annotations

import importlib
import json
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from xtrack.model import registry
from xtrack.model.constants import PHYSICS_BASELINES
from xtrack.model.xnet import synthetic_batch
from xtrack.pipeline.catalogue import RUN, check_names, resolve
from xtrack.pipeline.errors import InputError

OLD = Path(__file__).parent / "data" / "checkpoint_d9c6c66"
OLD_CKPT = OLD / "x-track-slstm-lstm_d9c6c66.pt"

TOY_MODULE = '''
from dataclasses import dataclass

import torch

from xtrack.model.base import ModelOutput, TrajectoryModel


@dataclass(frozen=True)
class ToyConfig:
    arch: str = "toy"


class Toy(TrajectoryModel):
    def forward(self, batch):
        return ModelOutput(xy=torch.zeros(batch.batch_size, batch.t_fut, 2))


PRESETS = {"toy": ToyConfig()}


def build(cfg):
    return Toy()
'''


def _clear() -> None:
    for f in (registry._modules, registry._presets, registry.catalogue):
        f.cache_clear()


@pytest.fixture
def fresh_catalogue(monkeypatch):
    """The catalogue rebuilt from a patched MODEL_MODULES, and rebuilt again from the real one afterwards."""
    _clear()
    yield monkeypatch
    monkeypatch.undo()
    _clear()


def test_the_catalogue_lists_exactly_the_registered_modules_presets():
    mods = [importlib.import_module(m) for m in registry.MODEL_MODULES]
    defined = {name: m.__name__ for m in mods for name in m.PRESETS}
    assert set(registry.preset_names()) == set(defined)
    assert {n: registry.entry(n).module for n in registry.preset_names()} == defined
    assert all(m.PRESETS for m in mods), "a registered module defines no preset"
    # the non-learned entries: the physics baselines and the shipped model, after the presets
    cat = registry.catalogue()
    assert [n for n, e in cat.items() if e.kind == registry.BASELINE] == list(PHYSICS_BASELINES)
    assert cat[registry.PRETRAINED].kind == registry.SHIPPED
    assert list(cat)[-len(PHYSICS_BASELINES) - 1:] == [*PHYSICS_BASELINES, registry.PRETRAINED]
    assert [e.trained for e in cat.values()].count(True) == len(defined)


def test_adding_a_model_is_one_module_and_one_line(tmp_path, fresh_catalogue):
    (tmp_path / "toy_model.py").write_text(TOY_MODULE)
    fresh_catalogue.syspath_prepend(str(tmp_path))
    fresh_catalogue.setattr(registry, "MODEL_MODULES", (*registry.MODEL_MODULES, "toy_model"))
    assert "toy" in registry.preset_names()
    e = registry.entry("toy")
    assert (e.kind, e.module, e.trained) == (registry.PRESET, "toy_model", True)
    model = registry.build_model(registry.preset("toy"))
    assert type(model).__name__ == "Toy"
    assert registry.config_from_dict(asdict(registry.preset("toy"))) == registry.preset("toy")
    assert resolve("toy").kind == registry.PRESET and not resolve("toy").predicts
    assert [x.name for x in check_names(("toy", "cv"))] == ["toy", "cv"]
    sys.modules.pop("toy_model", None)


def test_a_misspelt_registration_is_an_error_not_a_missing_model(fresh_catalogue):
    fresh_catalogue.setattr(registry, "MODEL_MODULES", (*registry.MODEL_MODULES, "xtrack.model.xnett"))
    with pytest.raises(RuntimeError, match="xtrack.model.xnett"):
        registry.preset_names()


def test_unknown_names_raise_listing_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown model preset 'x-trak'; known: .*x-track"):
        registry.preset("x-trak")
    with pytest.raises(ValueError, match="unknown model preset 'cv'"):  # a baseline has no config
        registry.preset("cv")
    with pytest.raises(InputError, match=r"unknown model\(s\) nope"):
        check_names(("x-track", "nope"))
    with pytest.raises(InputError, match="no such run, checkpoint or model"):
        resolve("no-such-model")
    assert registry.lookup("runs/x-track") is None


def test_the_alias_maps_the_old_name_once():
    """"x-track-slstm-lstm" was a second name of X-TRACK's config: not listed, but an old run naming it
    (train_config.json, --models of an earlier work directory) still trains, resumes and loads as x-track."""
    assert "x-track-slstm-lstm" not in registry.names()
    assert registry.preset("x-track-slstm-lstm") is registry.preset("x-track")
    assert registry.recipe("x-track-slstm-lstm") == registry.recipe("x-track")
    assert registry.entry("x-track-slstm-lstm").name == "x-track"
    assert check_names(("x-track-slstm-lstm",))[0].name == "x-track"


def test_resolve_kinds(tmp_path):
    assert resolve("cv").kind == registry.BASELINE and resolve("cv").checkpoint is None
    shipped = resolve(registry.PRETRAINED)
    assert shipped.kind == registry.SHIPPED and shipped.checkpoint.name == "best.pt" and shipped.predicts
    assert resolve(OLD_CKPT) == resolve(str(OLD_CKPT))
    run = resolve(OLD_CKPT)
    assert (run.kind, run.name, run.checkpoint) == (RUN, OLD_CKPT.stem, OLD_CKPT)
    (tmp_path / "cv").mkdir()  # a path of a baseline's name is a run reference: its checkpoint is missing
    with pytest.raises(InputError, match="best.pt missing"):
        resolve(tmp_path / "cv")


@pytest.mark.parametrize("base", ["x-track", "x-track-ctx"])
@pytest.mark.parametrize("kind", ["free", "maneuver"])
def test_modes_flags_give_the_named_presets(base, kind):
    """--modes / --mode-kind stay (they apply to any kinematic preset and any K); on the two presets that
    have named multi-modal variants they give exactly those variants' config and recipe."""
    from xtrack.pipeline.train_config import TrainConfig

    named = f"{base}-{'mm' if kind == 'free' else 'man'}"
    flags = TrainConfig(model=base, modes=6, mode_kind=None if kind == "free" else kind)
    assert flags.model_config() == registry.preset(named)
    assert flags.recipe() == TrainConfig(model=named).recipe()


def _predict(model, batch):
    with torch.inference_mode():
        return model.eval()(batch)


def test_old_checkpoint_predicts_as_before():
    """The checkpoint d9c6c66 wrote (preset x-track-slstm-lstm, now an alias) loads through the resolver
    ``predict`` uses as X-TRACK's config, and predicts (a) to the bit what a model built directly by its
    arch's module from the same config and weights predicts, (b) what d9c6c66 predicted. (b) is compared to
    1e-5 m, not to the bit: the recording's float32 rounding belongs to its CPU kernel (``capability``) and to
    the model code of its day, which other work may reorder; on the recording machine, at this change, it
    is bit-identical."""
    from xtrack.model import xnet
    from xtrack.pipeline.checkpoint import load_checkpoint
    from xtrack.pipeline.predict import resolve_model

    torch.manual_seed(0)
    model, name, prov, (ck, path) = resolve_model(str(OLD_CKPT))
    assert (name, path, prov["run"]) == (OLD_CKPT.stem, OLD_CKPT, str(OLD_CKPT))
    assert ck["train_config"]["model"] == "x-track-slstm-lstm"
    assert model.cfg == registry.preset("x-track")
    direct = xnet.build(registry.config_from_dict(load_checkpoint(OLD_CKPT)["config"]))
    direct.load_state_dict(ck["state_dict"])
    batch = synthetic_batch(40, seed=23)
    got, ref = _predict(model, batch), _predict(direct, batch)
    assert torch.equal(got.xy, ref.xy) and torch.equal(got.controls, ref.controls)
    want = torch.load(OLD / "predictions_d9c6c66.pt", weights_only=True)
    torch.testing.assert_close(got.xy, want["xy"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got.controls, want["controls"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(_predict(model, batch.index(slice(0, 1))).xy, want["xy1"], rtol=1e-5, atol=1e-5)


#: sha256 of the shipped checkpoint of d9c6c66 (``pipeline/pretrained/best.pt`` then)
SHIPPED_D9C6C66 = "f1b207016a123bc9a1198da4dcfd54c9a5cd12dfe182c11801dfec4f2d52e590"


def test_shipped_checkpoint_predicts_as_before():
    """``pretrained`` through the resolver predicts to the bit what its weights in a directly built
    x-track-ctx predict; the checkpoint shipped at d9c6c66 (``pretrained`` itself, or kept beside a newer
    shipped model under ``pipeline/pretrained/``) predicts within 1e-5 m of what d9c6c66 predicted (see
    above for why not to the bit there)."""
    import hashlib

    from xtrack.model import xtrack_ctx
    from xtrack.pipeline.checkpoint import PRETRAINED_DIR
    from xtrack.pipeline.predict import resolve_model

    model, name, prov, (ck, path) = resolve_model(registry.PRETRAINED)
    assert name == registry.PRETRAINED and path == resolve(registry.PRETRAINED).checkpoint
    direct = xtrack_ctx.build(xtrack_ctx.CtxConfig(**ck["config"]))
    direct.load_state_dict(ck["state_dict"])
    batch = synthetic_batch(40, seed=23)
    assert torch.equal(_predict(model, batch).xy, _predict(direct, batch).xy)
    old = [p for p in sorted(PRETRAINED_DIR.rglob("*.pt")) if hashlib.sha256(p.read_bytes()).hexdigest() == SHIPPED_D9C6C66]
    assert old, f"the checkpoint shipped at d9c6c66 is no longer under {PRETRAINED_DIR}"
    model = resolve_model(str(old[0]))[0]
    want = torch.load(OLD / "predictions_d9c6c66.pt", weights_only=True)["pretrained_xy"]
    torch.testing.assert_close(_predict(model, batch).xy, want, rtol=1e-5, atol=1e-5)


def test_the_cli_names_the_catalogue_without_importing_torch():
    """The names the CLI's help and defaults need (the baselines, ``pretrained``) come from
    ``model.constants``: `xtrack --help` stays fast (no torch, no model module at start-up)."""
    import subprocess

    code = "import sys, xtrack.cli.main; print('torch' in sys.modules, 'xtrack.model.registry' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_init_from_a_run_of_the_old_alias_name_trains_todays_entry():
    """--init of a run written under the alias (x-track-slstm-lstm) starts `--model x-track` (the same
    config object), by either name; another preset is still refused."""
    from xtrack.pipeline.train import _init_source
    from xtrack.pipeline.train_config import TrainConfig

    for name in ("x-track", "x-track-slstm-lstm"):
        cfg, ck, info = _init_source(TrainConfig(model=name, init=str(OLD_CKPT)), {"model", "init"})
        assert cfg.model == "x-track" and ck is not None and info["init"] == str(OLD_CKPT)
    with pytest.raises(InputError, match="differs from the model of --init"):
        _init_source(TrainConfig(model="x-traj", init=str(OLD_CKPT)), {"model", "init"})


#: the hyper-parameters that were module constants before they became config fields (model/modes.py,
#: xtrack_ctx.FEATURE_SCALES, baseline_parts.POSITION_SCALE_M, X-TRACK-ctx's sLSTM heads), with the values they
#: had: a checkpoint written before then has no such key and means exactly these (a new default here would
#: change what it predicts)
FORMER_CONSTANTS = {
    "brake_ratio": 0.8, "mode_wta_eps": 0.05, "mode_top_weight": 0.25, "mode_nll_weight": 0.1,
    "mode_cls_weight": 0.5, "mode_head_init_std": 1e-3, "mode_min_scale_m": 0.02,
    "feature_scales": (25.0, 4.0, 25.0, 4.0, 10.0, 1.0, 5.0, 1.0, 2.0, 0.1, 1.0, 1.0, 5.0, 2.0, 1.0),
    "position_scale_m": (25.0, 4.0), "slstm_heads": 4,
}


#: every preset's config as the code before these fields wrote it (asdict at 9d4393f; JSON: tuples as lists)
CONFIGS_9D4393F = json.loads((Path(__file__).parent / "data" / "configs_9d4393f.json").read_text())["configs"]


@pytest.mark.parametrize("name", sorted(CONFIGS_9D4393F))
def test_a_config_saved_before_the_former_constants_loads_as_the_preset(name):
    """Every preset's config as 9d4393f saved it (without the fields that were module constants; X-TRACK's with
    the retired output_activation / xy_output) loads as today's preset itself (the presets are what they were),
    the missing fields at the constants' values; a model built from it computes to the bit what one built from the
    preset computes, with the same weights."""
    from test_model_equivalence import fill_weights

    cfg = registry.preset(name)
    old = CONFIGS_9D4393F[name]
    loaded = registry.config_from_dict(old)
    assert loaded == cfg
    filled = {k: getattr(loaded, k) for k in FORMER_CONSTANTS if hasattr(loaded, k) and k not in old}
    assert filled and filled == {k: FORMER_CONSTANTS[k] for k in filled}
    assert registry.config_from_dict(json.loads(json.dumps(asdict(cfg)))) == cfg  # today's round trip
    batch = synthetic_batch(6, seed=4)
    models = []
    for c in (cfg, loaded):
        torch.manual_seed(0)
        m = registry.build_model(c)
        fill_weights(m)
        m.fit_normalization(batch)
        models.append(m)
    a, b = (_predict(m, batch) for m in models)
    assert torch.equal(a.xy, b.xy)


@pytest.mark.parametrize("ckpt", ["shipped", "d9c6c66"])
def test_old_checkpoints_carry_none_of_the_former_constants_and_load_their_values(ckpt):
    """The shipped checkpoint and the one d9c6c66 wrote store no such field; loaded, their configs hold the
    constants' values (so the predictions compared above are the constants' predictions)."""
    from xtrack.pipeline.checkpoint import load_checkpoint

    path = resolve(registry.PRETRAINED).checkpoint if ckpt == "shipped" else OLD_CKPT
    d = load_checkpoint(path)["config"]
    assert not set(d) & (set(FORMER_CONSTANTS) - {"slstm_heads"})  # (X-TRACK's config always had that one)
    cfg = registry.config_from_dict(dict(d))
    had = {k: getattr(cfg, k) for k in FORMER_CONSTANTS if hasattr(cfg, k)}
    assert had and had == {k: FORMER_CONSTANTS[k] for k in had}


def test_retired_fields_load_at_their_one_value_and_refuse_any_other(tmp_path):
    """d9c6c66's X-TRACK config carries output_activation / xy_output, options this version no longer has: at
    the value it still computes they are dropped on loading; a checkpoint asking for the removed variant is one
    clear error naming the field."""
    from xtrack.pipeline.checkpoint import load_checkpoint
    from xtrack.pipeline.predict import resolve_model

    ck = load_checkpoint(OLD_CKPT)
    assert {k: ck["config"][k] for k in registry.RETIRED_FIELDS["xnet"]} == registry.RETIRED_FIELDS["xnet"]
    assert registry.config_from_dict(ck["config"]) == registry.preset("x-track")
    for name, value in (("output_activation", True), ("xy_output", "abs")):
        with pytest.raises(ValueError, match=f"asks for {name}={value!r}"):
            registry.config_from_dict({**ck["config"], name: value})
        bad = tmp_path / f"{name}.pt"
        torch.save({**ck, "config": {**ck["config"], name: value}}, bad)
        with pytest.raises(InputError, match=f"{name}={value!r}, a variant this version no longer has"):
            resolve_model(str(bad))
