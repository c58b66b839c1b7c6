"""The command line is built from the configs: each setting's help, choices and bounds are declared once, in
its dataclass field (``model.config_fields.setting``), and both the config's checks and ``--help`` read them."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import pytest
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.cli.options import help_text
from xtrack.model.config_fields import Bounds, bounds, choice_problem
from xtrack.model.recipe import OPTIMIZERS, SAMPLINGS, SCHEDULES, TrainRecipe
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.sim.config import BOUNDS, OPTIONS, SimConfig
from xtrack.pipeline.train_config import PRESET_RECIPE, RECIPE_FIELDS, TrainConfig, TrainRuntime

RUNNER = CliRunner(env={"COLUMNS": "400"})


def _help(*cmd: str) -> str:
    r = RUNNER.invoke(app, [*cmd, "--help"])
    assert r.exit_code == 0, r.output
    return " ".join(r.stdout.split())  # one wide line per option; whitespace runs as one space


def test_every_recipe_field_is_an_optional_override_of_train_config_with_its_metadata():
    own = ("model", "seed", "device", "max_minutes", "init", "modes", "mode_kind")
    names = [f.name for f in fields(TrainConfig)]
    assert names == [*own, *(n for n in RECIPE_FIELDS if n != "init")]  # the order train_config.json keeps
    rec = {f.name: f for f in fields(TrainRecipe)}
    for f in fields(TrainConfig):
        if f.name in own:
            continue
        assert f.default is None and f.type == f"{rec[f.name].type} | None", f.name
        assert f.metadata["help"] == rec[f.name].metadata["help"] and f.metadata["unset"] == PRESET_RECIPE
        assert bounds(f) == bounds(rec[f.name]), f.name


def _outside(b: Bounds):
    """A value just outside ``b`` (below it where it has a lower end)."""
    if b.lo is not None:
        return b.lo if b.lo_open else (b.lo - 1 if isinstance(b.lo, int) else b.lo - 1e-9)
    return b.hi if b.hi_open else b.hi + 1


@pytest.mark.parametrize("name", [f.name for f in fields(TrainConfig) if bounds(f) is not None])
def test_each_declared_bound_is_what_validate_refuses(name):
    """Just inside passes, just outside is one error naming the option: the check reads the field."""
    b = bounds({f.name: f for f in fields(TrainConfig)}[name])
    bad = replace(TrainConfig(), **{name: _outside(b)})
    with pytest.raises(InputError, match=f"^--{name.replace('_', '-')}: out of range"):
        bad.validate()
    if b.lo is not None and not b.lo_open:
        replace(TrainConfig(), **{name: b.lo}).validate()


def test_bounds_hold_nan_outside_and_read_as_written():
    assert math.nan not in Bounds(0.0) and math.inf not in Bounds(0.0, math.inf, True, True)
    assert [Bounds(1).text(), Bounds(0.0, math.inf, True, True).text(), Bounds(0.0, 1.0).text(),
            Bounds(0.0, 1.0, hi_open=True).text(), Bounds(0, 2**31 - 1).text()] == [
        ">= 1", "> 0", "0..1", "in [0, 1)", "0..2147483647"]


def test_one_choice_check_for_recipe_and_runtime():
    assert choice_problem(TrainRecipe()) is None
    with pytest.raises(ValueError, match=r"^schedule 'step': expected one of constant, cosine, exponential$"):
        TrainRecipe(schedule="step")
    with pytest.raises(InputError, match=r"^--optimizer: optimizer 'sgd': expected one of adam, adamw$"):
        TrainConfig(optimizer="sgd").validate()
    with pytest.raises(InputError, match=r"^--precision: 'fp16': expected one of fp32, bf16$"):
        TrainRuntime(precision="fp16").validate()


def test_train_help_shows_the_configs_choices_bounds_and_defaults():
    h = _help("train")
    for choices in (OPTIMIZERS, SCHEDULES, SAMPLINGS):
        assert " | ".join(choices) in h
    assert help_text(TrainConfig, "mirror_p") == (
        f"{TrainRecipe.__dataclass_fields__['mirror_p'].metadata['help']} (0..1; default: {PRESET_RECIPE})")
    assert "in [0, 1); default: the preset's recipe" in h and "(>= 0; default: 0)" in h  # --warmup-frac, --seed
    assert f"(default: {TrainConfig.model})" in h and "(fp32 | bf16)" in h and "(1..1024)" in h


def test_simulate_bounds_and_help_come_from_the_sim_config_fields():
    sim = {f.name: f for f in fields(SimConfig)}
    assert OPTIONS == {"minutes": "--minutes", "seed": "--seed", "lanes": "--lanes", "frame_rate_hz": "--frame-rate"}
    assert all((sim[n].metadata["bounds"].lo, sim[n].metadata["bounds"].hi) == b for n, b in BOUNDS.items())
    assert BOUNDS["lanes"] == (1, 6) and BOUNDS["minutes"] == (1e-3, 180.0)
    h = _help("simulate")
    assert "lanes per carriageway (one recording) (1..6; default: 3)" in h
    assert "recorded minutes per recording after the warm-up (0.001..180; default: 2; 15 with --hours)" in h


# Every command's options against the configs they fill: an option named like a config field that declares
# itself with ``setting`` shows that field's help, choices and bounds and has the field's default (or None:
# the config's own default then applies). Each command lists the configs its options fill.
def _configs() -> dict[str, tuple]:
    from xtrack.orchestrate.crossval import CrossvalConfig
    from xtrack.pipeline.balance import BalanceConfig
    from xtrack.pipeline.derive import DeriveConfig
    from xtrack.pipeline.predict_config import PredictConfig
    from xtrack.pipeline.window import WindowConfig
    from xtrack.viz.config import VizConfig

    return {"derive": (DeriveConfig,), "balance": (BalanceConfig,), "window": (WindowConfig,),
            "train": (TrainConfig, TrainRuntime), "simulate": (SimConfig,), "predict": (PredictConfig,),
            "viz": (VizConfig,), "run": (TrainConfig, BalanceConfig), "crossval": (CrossvalConfig, TrainConfig, BalanceConfig)}


#: commands that word some options' help for their own use (run / crossval: "seed of splits, balancing and
#: training"); their choices, bounds and defaults are still the fields'
_OWN_WORDS = ("run", "crossval")


def _shown(value):
    """A config default as the command line spells it (a ratio tuple as ``a:b:c``)."""
    return ":".join(f"{v:g}" for v in value) if isinstance(value, tuple) else value


@pytest.mark.parametrize("cmd", sorted(_configs()))
def test_no_option_restates_its_config_fields_help_default_choices_or_bounds(cmd):
    import typer.main

    params = {p.name: p for p in typer.main.get_command(app).commands[cmd].params}
    checked = 0
    for cls in _configs()[cmd]:
        for f in fields(cls):
            p = params.pop(f.name, None)  # a name in two configs (seed, folds): the first listed fills it
            if p is None or "help" not in f.metadata:
                continue
            checked += 1
            assert cmd in _OWN_WORDS or p.help.startswith(f.metadata["help"]), (cmd, f.name, p.help)
            # crossval's anchors are its own config's (0.1 s): None there, and the help says so
            assert p.default is None or p.default == _shown(f.default), (cmd, f.name, p.default, f.default)
            if p.default is None and f.default is not None and "unset" not in f.metadata and cmd not in _OWN_WORDS:
                shown = f"{f.default:g}" if isinstance(f.default, float) else _shown(f.default)
                assert f"default: {shown}" in p.help, (cmd, f.name, p.help)  # typer cannot show it
            if f.metadata.get("choices"):
                assert f"({' | '.join(map(str, f.metadata['choices']))}" in p.help, (cmd, f.name)
            elif bounds(f) is not None and bounds(f).text():
                assert f"({bounds(f).text()}" in p.help, (cmd, f.name)
    assert checked, cmd


def _stage_configs():
    from xtrack.pipeline.balance import BalanceConfig
    from xtrack.pipeline.derive import DeriveConfig
    from xtrack.pipeline.window import WindowConfig

    return [DeriveConfig, BalanceConfig, WindowConfig]


@pytest.mark.parametrize("cls", _stage_configs(), ids=lambda c: c.__name__)
def test_each_stage_configs_bounds_and_choices_are_what_its_validate_refuses(cls):
    """derive / balance / window: just outside each declared bound, or a value not among the choices, is one
    error naming the option; each end that is allowed passes."""
    for f in fields(cls):
        opt = f"--{f.name.replace('_', '-')}"
        b = bounds(f)
        bad = [_outside(b)] if b is not None and b.lo is not None else []
        bad += [b.hi + 1] if b is not None and b.hi not in (None, math.inf) and not b.hi_open else []
        bad += ["bogus" if isinstance(f.default, str) else 99] if f.metadata.get("choices") else []
        for v in bad:
            with pytest.raises(InputError, match=f"^{opt}[ :]"):
                replace(cls(), **{f.name: v}).validate()
        ok = [e for e in (b.lo, b.hi) if e is not None and math.isfinite(e)] if b is not None else []
        for v in [*ok, *f.metadata.get("choices", ())]:
            if b is not None and (v == b.lo and b.lo_open or v == b.hi and b.hi_open):
                continue
            try:  # an allowed value may still break a rule between settings (a window longer than a segment)
                replace(cls(), **{f.name: v}).validate()
            except InputError as e:
                assert not str(e).startswith(opt), e


def test_crossval_seeds_parse_below_the_cli_with_the_same_error():
    from xtrack.orchestrate.crossval import CrossvalConfig, parse_seeds

    assert parse_seeds("0,1, 2,") == (0, 1, 2)
    for bad in ("0,0", "-1", "", "a,1", "1.5"):
        with pytest.raises(InputError, match=r"^--seeds: expected distinct non-negative integers like 0,1,2, got "):
            parse_seeds(bad)
    h = _help("crossval")  # the fold rule's minimum and the default are the config's
    assert f"number of group folds (3..1000; default: {CrossvalConfig.folds})" in h
    assert "anchor spacing, seconds (in (0, 1e+06]; default: 0.1)" in h


def test_predict_states_its_device_and_splits_once_and_the_cli_reads_them_without_torch():
    import subprocess
    import sys

    from xtrack.model.config_fields import field_of
    from xtrack.pipeline.predict_config import PRED_SPLITS, PredictConfig

    dev, train_dev = field_of(PredictConfig, "device"), field_of(TrainConfig, "device")
    assert (dev.default, dict(dev.metadata)) == (train_dev.default, dict(train_dev.metadata)) == (
        "auto", dict(train_dev.metadata))
    assert PRED_SPLITS == ("train", "val", "test", "all")
    assert "split to predict (train | val | test | all) [default: test]" in _help("predict")
    code = "import sys, xtrack.cli.main; print(any(m == 'torch' or m.startswith('torch.') for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "False\n"


def test_one_choice_check_in_the_model_code_and_mode_kinds_without_torch():
    """The learning-rate schedule and autocast refuse a value outside the recipe's choices with the configs'
    wording; --mode-kind's choices are ``model.constants.MODE_KINDS`` (the multi-modal head's own)."""
    import subprocess
    import sys

    import torch

    from xtrack.model.config_fields import check_choice
    from xtrack.model.constants import MODE_KINDS
    from xtrack.model.modes import check_modes
    from xtrack.model.training import autocast, lr_lambda

    with pytest.raises(ValueError, match=r"^schedule 'step': expected one of constant, cosine, exponential$"):
        lr_lambda("step", 10, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"^sampling 'x': expected one of uniform, balanced$"):
        check_choice("sampling", "x", SAMPLINGS)
    with pytest.raises(ValueError, match=r"^precision 'fp16': expected one of fp32, bf16$"):
        autocast("fp16", torch.device("cpu"))
    assert autocast("fp32", torch.device("cpu")) is not None and autocast("bf16", torch.device("cpu")) is not None
    for kind in MODE_KINDS:
        check_modes(6, kind)
    with pytest.raises(ValueError, match="mode_kind 'x'"):
        check_modes(6, "x")
    assert "(free | maneuver; default: free)" in _help("train")
    code = ("import sys, dataclasses, xtrack.cli.main, xtrack.pipeline.train_config as t; "
            "print(dict(t.TrainConfig.__dataclass_fields__['mode_kind'].metadata)['choices'], 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out == f"{MODE_KINDS} False\n"
