"""`xtrack run` and `xtrack demo`: every stage in order, each writing its artifact into one work directory.

Layout of ``WORKDIR``::

    tracks.parquet  derived.parquet  scenarios.parquet  windows.parquet
    runs/<model>/            (learned models: best.pt, last.pt, metrics.parquet)
    predictions/<model>.parquet
    report/                  (metrics.json, metrics.md, rmse_vs_horizon.png)
    viz.rrd

Stages are skipped when their stamp matches and a failure removes the later artifacts (``executor``).
Each stage is a closure over the real stage function of its module, its frozen config (stamped as a dict)
and its input/output paths inside the work directory. Stage configs are built from :class:`RunConfig`,
whose nested configs are the stages' own dataclasses: every default is the stage's.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from xtrack.model.constants import PHYSICS_BASELINES as PHYSICS_MODELS
from xtrack.model.constants import PRETRAINED
from xtrack.orchestrate.executor import Stage, execute
from xtrack.pipeline import io
from xtrack.pipeline.attention import sidecar_path
from xtrack.pipeline.balance import BalanceConfig
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.train_config import DEFAULT_MODEL, TrainConfig
from xtrack.pipeline.window import WindowConfig
from xtrack.viz.config import VizConfig

#: what `run`, `demo` and `crossval` train and score when no --models are given: the recommended model,
#: the paper's two and the physics baselines
DEFAULT_MODELS: tuple[str, ...] = (DEFAULT_MODEL, "x-track", "x-traj", *PHYSICS_MODELS)
#: `xtrack demo` also shows the shipped model beside the freshly trained one
DEMO_MODELS: tuple[str, ...] = (DEFAULT_MODEL, PRETRAINED, "x-track", "x-traj", *PHYSICS_MODELS)


@dataclass(frozen=True)
class RunConfig:
    """Everything `xtrack run` needs. ``balance`` / ``window`` / ``train`` are the stages' own configs
    (``train.model`` is replaced by each entry of ``models``); they are stamped too."""

    source: tuple[str, ...]
    fmt: str
    workdir: str
    models: tuple[str, ...] = DEFAULT_MODELS
    workers: int = 1
    balance: BalanceConfig = field(default_factory=BalanceConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    viz_scenarios: int = VizConfig.scenarios


def artifact_paths(workdir: Path) -> dict[str, Path]:
    return {
        "tracks": workdir / "tracks.parquet",
        "derived": workdir / "derived.parquet",
        "scenarios": workdir / "scenarios.parquet",
        "windows": workdir / "windows.parquet",
        "runs": workdir / "runs",
        "predictions": workdir / "predictions",
        "report": workdir / "report",
        "viz": workdir / "viz.rrd",
    }


def check_models(models: tuple[str, ...]) -> None:
    """InputError unless every entry of --models is a catalogue name (``pipeline.catalogue.check_names``)."""
    from xtrack.pipeline.catalogue import check_names

    check_names(models)


def _check_train(tc: TrainConfig, run_dir: Path) -> None:
    from xtrack.model.training import resolve_device
    from xtrack.pipeline.train import RUN_FILES

    tc.validate()
    try:
        resolve_device(tc.device)
    except ValueError as e:
        raise InputError("--device", str(e)) from None
    io.check_output(run_dir, "train", "run directory", kind="dir", files=RUN_FILES)


def _check_predict(pred: Path) -> None:
    from xtrack.pipeline.attention import STAGE
    from xtrack.pipeline.predictions import check_predictions_output

    check_predictions_output(pred)
    io.check_output(sidecar_path(pred), STAGE, "attention artifact")


def check_evaluate(report: Path) -> None:
    from xtrack.pipeline.report import check_report_output

    check_report_output(report)


#: a learned model trained with several seeds is reported once per seed as NAME@seedS
SEED_SEP = "@seed"


def model_names(models: tuple[str, ...], seeds: tuple[int, ...]) -> list[tuple[str, str, int | None]]:
    """(reported name, preset or baseline, training seed or None) for every model x seed: one entry per
    learned model and seed (named NAME@seedS when there are several seeds), one per physics baseline and
    for the shipped ``pretrained`` model (neither is trained)."""
    from xtrack.model.registry import entry

    out = []
    for m in models:
        if not entry(m).trained:
            out.append((m, m, None))
        else:
            out += [(m if len(seeds) == 1 else f"{m}{SEED_SEP}{s}", m, s) for s in seeds]
    return out


def model_stages(models: tuple[str, ...], windows: Path, runs: Path, preds: Path, train_cfg: TrainConfig,
                 suffix: str = "", seeds: tuple[int, ...] | None = None, train_windows: Path | None = None
                 ) -> tuple[list[Stage], list[Path]]:
    """train + predict (test split of ``windows``) stages of every model (and seed: ``seeds`` default the
    train config's own), predictions at ``preds/<name>.parquet``; the learned models train on
    ``train_windows`` (default ``windows``: e.g. the literature's samples, scored on the paper's windows)."""
    from xtrack.pipeline.train import train

    stages: list[Stage] = []
    pred_paths: list[Path] = []
    fit_on = windows if train_windows is None else train_windows
    for name, m, seed in model_names(models, seeds or (train_cfg.seed,)):
        pred = preds / f"{name}.parquet"
        pred_paths.append(pred)
        if seed is not None:
            run_dir = runs / name
            tc = replace(train_cfg, model=m, seed=seed)
            stages.append(Stage(f"train:{name}{suffix}", run_dir, {"windows": fit_on}, asdict(tc),
                                lambda tc=tc, run_dir=run_dir: train(fit_on, run_dir, tc,
                                                                     progress=sys.stderr.isatty()),
                                is_dir=True, check=lambda tc=tc, run_dir=run_dir: _check_train(tc, run_dir)))
        stages.append(_predict_stage(name, m, seed, windows, runs, pred, "test", suffix))
    return stages, pred_paths


def predict_stages(models: tuple[str, ...], windows: Path, runs: Path, preds: Path, seeds: tuple[int, ...],
                   split: str, suffix: str) -> tuple[list[Stage], list[Path]]:
    """predict stages of every model x seed on ``split`` of ``windows``, the learned ones from the runs that
    :func:`model_stages` trains into ``runs`` (so they come after them), predictions at ``preds/<name>.parquet``."""
    named = model_names(models, seeds)
    paths = [preds / f"{name}.parquet" for name, _, _ in named]
    return [_predict_stage(name, m, seed, windows, runs, p, split, suffix)
            for (name, m, seed), p in zip(named, paths)], paths


#: where run / crossval predict, whatever their --device (the training's; README): predictions equal to the
#: bit on every machine, and the predict stages' recorded config as before PredictConfig's default became auto
PREDICT_DEVICE = "cpu"


def _predict_stage(name: str, m: str, seed: int | None, windows: Path, runs: Path, pred: Path, split: str,
                   suffix: str) -> Stage:
    """Predict ``split`` of ``windows`` with run ``runs/name`` (learned) or ``m`` itself (baseline, shipped)."""
    from xtrack.pipeline.catalogue import resolve
    from xtrack.pipeline.predict import predict
    from xtrack.pipeline.predict_config import PredictConfig

    tag = "" if split == "test" else f":{split}"  # (test keeps the stage names of earlier work dirs)
    if seed is None:  # physics baseline or the shipped model: predict only
        pc = PredictConfig(source=m, split=split, name=m, device=PREDICT_DEVICE)
        ck = resolve(m).checkpoint  # the shipped model's file (a baseline has none)
        inputs = {"windows": windows} | ({"run": ck} if ck is not None else {})
        return Stage(f"predict:{m}{suffix}{tag}", pred, inputs, asdict(pc),
                     lambda pc=pc, pred=pred: predict(windows, pred, pc), check=lambda pred=pred: _check_predict(pred))
    run_dir = runs / name
    pc = PredictConfig(source=str(run_dir), split=split, name=name, device=PREDICT_DEVICE)
    return Stage(f"predict:{name}{suffix}{tag}", pred, {"windows": windows, "run": run_dir / "best.pt"},
                 {k: v for k, v in asdict(pc).items() if k != "source"},
                 lambda pc=pc, pred=pred: predict(windows, pred, pc), check=lambda pred=pred: _check_predict(pred))


def plan(cfg: RunConfig) -> list[Stage]:
    """The ordered stage list for ``cfg``."""
    from xtrack.pipeline.derive import DeriveConfig, derive
    from xtrack.pipeline.evaluate import evaluate
    from xtrack.pipeline.ingest import adapter, ingest
    from xtrack.pipeline.window import window
    from xtrack.viz.recording import check_out as check_viz

    check_models(cfg.models)
    wd = Path(cfg.workdir)
    p = artifact_paths(wd)
    sources = [Path(s) for s in cfg.source]
    d_cfg = DeriveConfig()
    b_cfg, w_cfg = cfg.balance, cfg.window
    src_inputs = {f"source{i}": s for i, s in enumerate(sources)}
    from xtrack.pipeline.balance import balance

    def out(key: str, stage: str, what: str, config=None):
        """The stage check: its config is valid and its artifact path acceptable (``io.check_output``)."""
        def check() -> None:
            if config is not None:
                config.validate()
            io.check_output(p[key], stage, what, inputs=sources)
        return check

    stages = [
        Stage("ingest", p["tracks"], src_inputs, {"format": cfg.fmt},
              lambda: ingest(sources, cfg.fmt, p["tracks"], workers=cfg.workers),
              check=lambda: (adapter(cfg.fmt), out("tracks", "ingest", "tracks table")())),
        Stage("derive", p["derived"], {"tracks": p["tracks"]}, asdict(d_cfg),
              lambda: derive(p["tracks"], p["derived"], d_cfg, workers=cfg.workers),
              check=out("derived", "derive", "derived table", d_cfg)),
        Stage("balance", p["scenarios"], {"derived": p["derived"]}, asdict(b_cfg),
              lambda: balance(p["derived"], p["scenarios"], b_cfg),
              check=out("scenarios", "balance", "scenarios table", b_cfg)),
        Stage("window", p["windows"], {"derived": p["derived"], "scenarios": p["scenarios"]}, asdict(w_cfg),
              lambda: window(p["derived"], p["scenarios"], p["windows"], w_cfg, workers=cfg.workers),
              check=out("windows", "window", "windows file", w_cfg)),
    ]
    m_stages, pred_paths = model_stages(cfg.models, p["windows"], p["runs"], p["predictions"], cfg.train)
    stages += m_stages
    stages.append(Stage("evaluate", p["report"], {"windows": p["windows"]} | {m: q for m, q in zip(cfg.models, pred_paths)},
                        {"models": list(cfg.models)},
                        lambda: evaluate(pred_paths, p["windows"], p["report"]), is_dir=True,
                        check=lambda: check_evaluate(p["report"])))
    # Learned models that return attention write it beside their predictions; models without attention
    # (physics baselines, CS-LSTM) write none, and a missing sidecar is an absent optional input.
    from xtrack.pipeline.catalogue import is_baseline

    att_paths = {f"attention:{m}": sidecar_path(q) for m, q in zip(cfg.models, pred_paths) if not is_baseline(m)}
    stages.append(Stage("viz", p["viz"], {"windows": p["windows"]} | {m: q for m, q in zip(cfg.models, pred_paths)}
                        | att_paths, {"scenarios": cfg.viz_scenarios},
                        lambda: _viz(p["windows"], pred_paths, list(att_paths.values()), p["derived"], p["viz"],
                                     cfg.viz_scenarios),
                        check=lambda: check_viz(p["viz"], inputs=sources)))
    return stages


def _viz(windows: Path, preds: list[Path], attention: list[Path], tracks: Path, out: Path, n: int) -> None:
    from xtrack.viz.recording import write_recording
    from xtrack.viz.scene import load_scene

    scene = load_scene(windows, preds, attention=[a for a in attention if a.is_file()], tracks=tracks,
                       cfg=VizConfig(scenarios=n))
    write_recording(scene, out)


def check_workdir(workdir: str | Path) -> Path:
    """A work directory must be absent or a directory; each artifact in it is checked by its stage."""
    return io.check_output(workdir, "run", "work directory", kind="workdir")


def run(cfg: RunConfig) -> dict[str, str]:
    check_workdir(cfg.workdir)
    for s in cfg.source:
        if not Path(s).exists():
            raise InputError(s, "source not found")
    return execute(plan(cfg))  # (every writer creates its folders: nothing exists before the checks pass)


@dataclass(frozen=True)
class DemoConfig:
    """`xtrack demo`: a simulated highway of ``minutes`` (seed = the run's training seed), split into
    ``segment_s`` time segments, every model trained for ``epochs`` epochs (fewer where early stopping
    ends it), one pass over the train split each.

    The budget is counted in epochs and optimiser steps, never in seconds, so the demo's table is the same
    on a fast and on a loaded machine; it is chosen so that the whole demo takes about a minute and a half
    on 2 idle cores (docs/benchmarks.md). ``max_minutes`` per model is only a safety net against a
    machine far too slow to finish (a cap that ends a training says so, and the report marks the model).
    ``min_epoch_steps`` 0: one pass per epoch, whatever the recipe says (the x-track-ctx recipe's
    small-data rule would make 5 passes of the demo's ~800 train windows, 5x the training time)."""

    minutes: float = 10.0
    segment_s: float = 30.0
    epochs: int = 30
    max_minutes: float = 60.0
    min_epoch_steps: int = 0


def check_sim_dir(out_dir: str | Path) -> Path:
    """``xtrack simulate`` / ``demo`` output folder: absent, empty or one an earlier simulate wrote (its
    ``io.MANIFEST``): simulate writes fixed names (``01_tracks.csv``, ...) that must not replace a user's files."""
    return io.check_output(out_dir, "simulate", "simulation folder", kind="dir")


def simulate_into(sim_cfg, out_dir: str | Path, fmt: str = "highd") -> list[Path]:
    """``pipeline.sim.simulate`` into a checked folder (it records the files it writes in the folder's
    manifest, so a later simulate or demo may replace exactly those)."""
    from xtrack.pipeline.sim import simulate

    out_dir = check_sim_dir(out_dir)
    sim_cfg.validate()
    return simulate(sim_cfg, out_dir, fmt=fmt)


def demo(workdir: Path, dcfg: DemoConfig = DemoConfig(), models: tuple[str, ...] = DEMO_MODELS,
         seed: int = 0) -> dict[str, str]:
    """Simulate a highway into ``WORKDIR/sim`` (skipped when its config is unchanged), then run every stage.
    Every stage (the simulation included) is checked before anything runs."""
    from xtrack.pipeline.sim import SimConfig

    workdir = Path(workdir)
    check_workdir(workdir)
    sim_dir = workdir / "sim"
    cfg = RunConfig(source=(str(sim_dir),), fmt="highd", workdir=str(workdir), models=models,
                    balance=BalanceConfig(seed=seed, segment_s=dcfg.segment_s),
                    train=TrainConfig(seed=seed, epochs=dcfg.epochs, max_minutes=dcfg.max_minutes,
                                      min_epoch_steps=dcfg.min_epoch_steps))
    sim_cfg = SimConfig(minutes=dcfg.minutes, seed=seed)
    sim = Stage("simulate", sim_dir, {}, asdict(sim_cfg), lambda: simulate_into(sim_cfg, sim_dir, fmt="highd"),
                is_dir=True, check=lambda: (sim_cfg.validate(), check_sim_dir(sim_dir)))
    return execute([sim, *plan(cfg)])
