"""The ``train`` stage: fit a registry model on windows.parquet, early stopping on validation ADE.

The recipe (optimiser, learning rate and schedule, weight decay, clipping, batch size, epochs, patience,
augmentation, class sampling) is the model preset's own (``model.recipe``; the paper's presets keep the
paper's: Adam, lr 1e-3, batch 32); any field can be overridden. ``init`` starts from the weights (and the
input normalisation) of another run or of the shipped ``pretrained`` model: fine-tuning.

Run directory ``runs/NAME``::

    train_config.json   TrainConfig as resolved (every recipe field filled) + the model config + inputs
    best.pt             checkpoint with the lowest validation ADE   (``pipeline.checkpoint``)
    last.pt             checkpoint after the latest epoch (what ``--resume`` continues from)
    metrics.parquet     one row per epoch: RUN_METRICS columns

Every file is written atomically, so a crash never leaves a half-written checkpoint; a killed run resumed
with ``--resume`` ends with the same weights and metrics as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, fields, replace
from pathlib import Path

import polars as pl
import torch
from rich.progress import Progress

from xtrack.model.batch import WindowBatch
from xtrack.model.collective import any_rank
from xtrack.model.recipe import NO_INIT, epoch_passes, steps_per_epoch
from xtrack.model.training import (
    epoch_order,
    evaluate_ade_fde,
    lr_lambda,
    make_optimizer,
    resolve_device,
    seed_everything,
    set_cuda_math,
    stream_order,
    train_epoch,
)
from xtrack.pipeline import distributed, io
from xtrack.pipeline.checkpoint import (
    BEST,
    LAST,
    Checkpoint,
    build,
    check_geometry,
    cpu_state,
    load_checkpoint,
    model_from_checkpoint,
    resolve_run,
    restore_rng,
    rng_state,
    save_checkpoint,
    windows_geometry,
)
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.finetune import heads_differ_only, shared_init
from xtrack.pipeline.runner import progress as progress_bar
from xtrack.pipeline.schema import EPOCH, LR, RUN_METRICS, TRAIN_LOSS, VAL_ADE, VAL_FDE
from xtrack.pipeline.train_config import (  # noqa: F401 (re-exported)
    DEFAULT_MODEL,
    FIXED_ON_RESUME,
    TrainConfig,
    TrainRuntime,
    time_cap,
    time_cap_text,
)
from xtrack.pipeline.windows import read_windows_meta

METRICS_FILE = "metrics.parquet"
CONFIG_FILE = "train_config.json"
#: every file train writes into its run directory (besides ``io.MANIFEST``)
RUN_FILES = (CONFIG_FILE, BEST, LAST, METRICS_FILE)


def _write_text(text: str, path: Path) -> None:
    with io.atomic_path(path) as tmp:
        tmp.write_text(text)


def _resolve_resume(out: Path, cfg: TrainConfig, given: set[str]) -> TrainConfig:
    """The config a resumed run continues with: the saved one, with epochs / max_minutes / device taken
    from the command line when given; any other option that differs from the saved run is an error."""
    cfg_path = out / CONFIG_FILE
    if not (out / LAST).is_file() or not cfg_path.is_file():
        raise InputError(out, f"nothing to resume: {LAST} or {CONFIG_FILE} missing")
    try:
        saved_train = json.loads(cfg_path.read_text())["train"]
        # runs saved before these recipe fields existed made one pass per epoch (epochs of no fixed step
        # count, no exponential decay) and, with init null, started from random weights
        saved = TrainConfig(**{"min_epoch_steps": 0, "epoch_steps": 0, "lr_decay": 1.0, **saved_train,
                               "init": saved_train.get("init") or NO_INIT})
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(cfg_path, f"not a valid train config ({e})") from None
    for f in FIXED_ON_RESUME:
        if f in given and getattr(cfg, f) != getattr(saved, f):
            raise InputError(f"--{f.replace('_', '-')}", f"{getattr(cfg, f)!r} differs from the run being "
                             f"resumed ({getattr(saved, f)!r})")
    upd = {f: getattr(cfg, f) for f in ("epochs", "max_minutes", "device") if f in given}
    return replace(saved, **upd)


def _load_split(windows: Path, split: str) -> WindowBatch:
    from xtrack.pipeline.windows import load_windows

    batch, _, _ = load_windows(windows, split)
    return batch


def _write_metrics(rows: list[dict], out: Path, meta: dict) -> None:
    cols = [c.name for c in RUN_METRICS]
    df = pl.DataFrame({c: [r[c] for r in rows] for c in cols}, schema={c.name: c.dtype for c in RUN_METRICS})
    io.write_parquet(df, out / METRICS_FILE, meta)


def _init_source(cfg: TrainConfig, given: set[str]) -> tuple[TrainConfig, Checkpoint | None, dict]:
    """(config with the init run's model and ``init`` filled in, its checkpoint, provenance), the starting
    weights being ``cfg.init`` or, when None, the preset's recipe's; (config, None, {}) for "none"."""
    if cfg.init is None:
        cfg = replace(cfg, init=cfg.recipe().init)
    named_by_recipe = cfg.init == cfg.recipe().init
    if cfg.init == NO_INIT:
        return cfg, None, {}
    path = resolve_run(cfg.init)
    ck = load_checkpoint(path)
    from xtrack.model.registry import ALIASES

    # a run of an older name (``registry.ALIASES``) starts today's entry of the same config
    src_model = (ck.train_config or {}).get("model")
    src_model = ALIASES.get(src_model, src_model)
    if cfg.model in ALIASES:
        cfg = replace(cfg, model=ALIASES[cfg.model])
    info = {"init": str(cfg.init), "init_checkpoint": io.hash_file(path)}
    heads = "model" in given or named_by_recipe or bool({"modes", "mode_kind"} & given) \
        or (cfg.modes, cfg.mode_kind) != (None, None)
    if src_model is not None and heads and heads_differ_only(cfg.model_config(), ck.config or {}):
        # another head on the same network (a multi-modal preset, or --modes, from the single-mode weights)
        return cfg, ck, {**info, "init_shared": True}
    if "model" in given and src_model is not None and cfg.model != src_model:
        raise InputError("--model", f"{cfg.model!r} differs from the model of --init {cfg.init} ({src_model!r})")
    if src_model is not None:
        cfg = replace(cfg, model=src_model)
    src_cfg = ck.config or {}
    for f in ("modes", "mode_kind"):
        if f in given and getattr(cfg, f) is not None and getattr(cfg, f) != src_cfg.get(f, getattr(cfg, f)):
            raise InputError(f"--{f.replace('_', '-')}", f"{getattr(cfg, f)!r} differs from the model of --init "
                             f"{cfg.init} ({src_cfg.get(f)!r})")
    return cfg, ck, info


def train(
    windows: str | Path, out: str | Path, cfg: TrainConfig, resume: bool = False,
    given: set[str] | None = None, progress: bool = True, allow_other_data: bool = False,
    runtime: TrainRuntime = TrainRuntime(),
) -> dict:
    """Train ``cfg.model`` on the train split of ``windows`` into run directory ``out``.

    ``given``: names of TrainConfig fields the user set explicitly (for --resume consistency checks; None =
    all). ``allow_other_data``: let --resume continue on a windows file other than the one the run started
    on (refused otherwise: the run would claim epochs it never trained on that data). ``runtime``: precision
    (``runtime.nproc`` is the launcher's business, :mod:`pipeline.distributed`). Returns a summary
    {"epochs_run", "epoch", "best_epoch", "best_val_ade", "stop_reason", "out"}. Nothing is created at
    ``out`` before the inputs have been validated.

    Started by torchrun (``xtrack train --nproc N``, or ``torchrun ... -m xtrack.cli.main train``), every
    process runs this function: each validates the same inputs and trains its share of every global
    mini-batch (``model.training.train_epoch``) under ``DistributedDataParallel``; only global rank 0 writes
    files and shows progress. With more than one process, dropout masks are drawn per rank (reseeded per
    epoch), so such a run matches a single-process one to float rounding only for models without dropout.
    """
    windows, out = Path(windows), Path(out)
    runtime = runtime.validate()
    worker = distributed.worker_env()
    rank = 0 if worker is None else worker.rank
    given = {f.name for f in fields(TrainConfig)} if given is None else given
    io.check_output(out, "train", "run directory", kind="dir", files=RUN_FILES,
                    inputs=[windows, *([Path(cfg.init)] if cfg.init not in (None, NO_INIT) else [])])
    io.check_file(windows)
    if resume:
        cfg = _resolve_resume(out, cfg, given)
    elif (out / LAST).exists():
        raise InputError(out, "already holds a run; pass --resume to continue it or choose another --out")
    from_recipe = cfg.init is None
    cfg, init_ck, init_info = _init_source(cfg, given) if not resume else (cfg, None, {})
    cfg = cfg.validate().resolved()
    try:
        device = resolve_device(cfg.device, None if worker is None else worker.local_rank)
    except ValueError as e:
        raise InputError("--device", str(e)) from None
    windows_hash = io.hash_file(windows)
    if resume and not allow_other_data:
        saved_inputs = json.loads((out / CONFIG_FILE).read_text()).get("inputs", {})
        if saved_inputs.get("windows") not in (None, windows_hash):
            raise InputError(windows, f"is not the windows file run {out} was trained on; pass "
                             "--allow-other-data to continue on it anyway")

    if resume:  # a run continues on windows of its own geometry, even with --allow-other-data
        check_geometry(load_checkpoint(out / LAST), out / LAST, read_windows_meta(windows), windows)
    train_b = _load_split(windows, "train")
    if train_b.batch_size == 0:
        raise InputError(windows, "no windows in the train split")
    val_b = _load_split(windows, "val")
    val_name = "val"
    if val_b.batch_size == 0:
        # tiny data sets can have an empty val split; stopping on train ADE is the only option left
        if rank == 0:
            print(f"warning: {windows}: val split is empty, early stopping uses the train split", file=sys.stderr)
        val_b, val_name = train_b, "train"
    select_last = val_b.batch_size < cfg.min_val_windows
    if select_last and rank == 0:
        # (what this means, not what will happen: a wall-clock cap may still end the run early, and says so)
        print(f"warning: {windows}: {val_b.batch_size} {val_name} windows (< {cfg.min_val_windows}) are too few to "
              f"pick an epoch: no early stopping, best.pt is the last epoch trained", file=sys.stderr)
    if init_ck is not None and init_info.get("init_shared") and rank == 0:
        why = "the preset's recipe; " if from_recipe else ""
        print(f"{cfg.model}: starting from the weights of --init {cfg.init}: its encoder, interaction and "
              f"decoder, with new heads ({why}--init none trains from a random start)", file=sys.stderr)
    elif from_recipe and init_ck is not None and rank == 0:
        print(f"{cfg.model}: starting from the weights of --init {cfg.init} (the preset's recipe; --init none "
              f"trains from a random start)", file=sys.stderr)

    bar = progress_bar(extra=("loss {task.fields[loss]}",), enabled=progress and rank == 0, transient=False)
    with _kept_on_success(bar), distributed.process_group(worker, device):
        return _fit(windows, out, cfg, resume, runtime, worker, device, train_b, val_b, val_name, select_last,
                    init_ck, init_info, windows_hash, bar)


@contextlib.contextmanager
def _kept_on_success(bar: Progress) -> Iterator[Progress]:
    """The progress bar for the block: its last frame stays after a completed run; a failed or stopped
    one (e.g. a data-parallel process stopped because another died) leaves only its error line."""
    bar.start()
    try:
        yield bar
    except BaseException:
        bar.live.transient = True
        bar.live.stop()  # not bar.stop(): that adds an empty line on non-terminals
        raise
    bar.stop()


def _to_device(batch: WindowBatch, device: torch.device) -> WindowBatch:
    """The whole split on ``device`` once: through page-locked memory and asynchronous copies on CUDA."""
    if device.type == "cuda":
        return batch.pin_memory().to(device, non_blocking=True)
    return batch.to(device)


def _fit(windows: Path, out: Path, cfg: TrainConfig, resume: bool, runtime: TrainRuntime,
         worker: distributed.Worker | None, device: torch.device, train_b: WindowBatch, val_b: WindowBatch,
         val_name: str, select_last: bool, init_ck: Checkpoint | None, init_info: dict, windows_hash: str,
         bar: Progress) -> dict:
    """The training loop of :func:`train` (inputs validated; inside the job's process group, if any)."""
    rank, world = (0, 1) if worker is None else (worker.rank, worker.world)
    writer = rank == 0
    from xtrack.model.registry import config_from_dict

    seed_everything(cfg.seed)
    set_cuda_math(runtime.precision)
    last_ck = load_checkpoint(out / LAST) if resume else None
    if last_ck is None and init_info.get("init_shared"):
        # a new head on the source's network: its encoder, interaction, decoder and input normalisation
        model_cfg = cfg.model_config()
        model = build(model_cfg)
        shared_init(model, init_ck, cfg.init)
    elif init_ck is not None or last_ck is not None:
        # fine-tuning: the source's weights and fitted input normalisation; resuming: the run's own
        src = init_ck if last_ck is None else last_ck
        model = model_from_checkpoint(src, cfg.init if last_ck is None else out / LAST)
        model_cfg = config_from_dict(dict(src.config))
        if last_ck is not None and last_ck.train_state_dict is not None:  # with a weight average: the raw weights
            model.load_state_dict(last_ck.train_state_dict)
    else:
        model_cfg = cfg.model_config()  # the preset, with --modes / --mode-kind applied
        model = build(model_cfg)  # (checkpoint.build: registry.build_model without PyG temp files)
        model.fit_normalization(train_b)  # on the train split only; saved as buffers in the state dict
    model.to(device)
    geometry = windows_geometry(read_windows_meta(windows), windows)  # recorded in every checkpoint (predict checks it)
    opt = make_optimizer(model, cfg.optimizer, cfg.lr, cfg.weight_decay)
    passes = 1 if cfg.epoch_steps > 0 else epoch_passes(train_b.batch_size, cfg.batch_size, cfg.min_epoch_steps)
    n_batches = steps_per_epoch(train_b.batch_size, cfg.batch_size, cfg.min_epoch_steps, cfg.epoch_steps)
    if writer and cfg.epoch_steps > 0:
        print(f"{windows}: {cfg.epochs} epochs x {cfg.epoch_steps} optimiser steps = {cfg.epochs * cfg.epoch_steps} "
              f"updates of {cfg.batch_size} windows ({cfg.epoch_steps * cfg.batch_size / train_b.batch_size:.3g} passes "
              f"over the {train_b.batch_size} train windows per epoch)", file=sys.stderr)
    elif passes > 1 and writer:
        print(f"{windows}: {train_b.batch_size} train windows are {math.ceil(train_b.batch_size / cfg.batch_size)} "
              f"steps per pass (< min_epoch_steps {cfg.min_epoch_steps}): {passes} passes per epoch", file=sys.stderr)
    total_steps = n_batches * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lr_lambda(cfg.schedule, total_steps, cfg.warmup_frac, cfg.min_lr_ratio, cfg.lr_decay, n_batches))
    ema = None
    if cfg.ema_epochs > 0:
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        decay = 1.0 - 1.0 / (cfg.ema_epochs * n_batches)
        ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(max(0.0, decay)), use_buffers=True)
    history: list[dict] = []
    start_epoch, best_ade, best_epoch, bad = 0, math.inf, 0, 0
    if last_ck is not None:
        ck = last_ck
        if ema is not None:
            ema.load_state_dict(ck.ema)
        opt.load_state_dict(ck.optimizer)
        if ck.scheduler is not None:
            sched.load_state_dict(ck.scheduler)
        # (rows of runs saved before RUN_METRICS lost its wall-clock column keep only the columns it has)
        history = [{c.name: r[c.name] for c in RUN_METRICS} for r in ck.metrics]
        start_epoch, best_ade, best_epoch, bad = ck.epoch, ck.best_val_ade, ck.best_epoch, ck.bad_epochs
        restore_rng(ck.rng, device)
        init_info = {k: v for k, v in json.loads((out / CONFIG_FILE).read_text()).items()
                     if k in ("init", "init_checkpoint", "init_shared")}

    train_dev, val_dev = _to_device(train_b, device), _to_device(val_b, device)
    # every process holds the same weights (rank 0's, broadcast by DDP) and the same optimiser state
    loss_fn = None if worker is None else distributed.wrap(model, train_dev.index(slice(0, 2)), runtime.precision)
    inputs = {"windows": windows_hash}
    record = {"train": asdict(cfg), "model": asdict(model_cfg), "inputs": inputs, "val_split": val_name,
              **init_info}
    if runtime.precision != TrainRuntime.precision or worker is not None:
        # how this invocation computed (absent: float32 in one ordinary process, as every run before this
        # key existed)
        record["runtime"] = {"precision": runtime.precision, "world_size": world,
                             "backend": None if worker is None else torch.distributed.get_backend()}
    if writer:
        out.mkdir(parents=True, exist_ok=True)
        io.write_manifest(out, "train", RUN_FILES)
        _write_text(json.dumps(record, indent=2, sort_keys=True) + "\n", out / CONFIG_FILE)
    meta = {"stage": "train", "config": asdict(cfg), "model": asdict(model_cfg), "inputs": inputs}

    deadline = None if cfg.max_minutes is None else time.monotonic() + 60.0 * cfg.max_minutes
    stop = "early_stopping" if bad >= cfg.patience else "epochs"
    epochs_run = 0
    task = bar.add_task("train", total=n_batches, loss="-")  # "-" until the first mini-batch's loss
    for epoch in range(start_epoch + 1, cfg.epochs + 1):
        if stop == "early_stopping":
            break
        bar.reset(task, total=n_batches, description=f"epoch {epoch}/{cfg.epochs}")

        def on_step(i: int, lv: float) -> None:
            bar.update(task, completed=i, loss=f"{lv:.4f}")

        if hasattr(model, "set_epoch"):  # models with a loss schedule (CS-LSTM: MSE, then NLL)
            model.set_epoch(epoch - 1)
        if world > 1:
            distributed.seed_rank(cfg.seed, epoch, rank)
        order = (stream_order(train_b.maneuver, cfg.sampling, cfg.seed, epoch, cfg.epoch_steps, cfg.batch_size)
                 if cfg.epoch_steps > 0 else epoch_order(train_b.maneuver, cfg.sampling, cfg.seed, epoch, passes))
        loss, _, timed_out = train_epoch(
            model, opt, train_dev, cfg.batch_size, order, deadline, on_step, scheduler=sched,
            grad_clip=cfg.grad_clip, mirror_p=cfg.mirror_p, aug_seed=(cfg.seed, epoch),
            after_step=None if ema is None else ema.update_parameters, loss_fn=loss_fn,
            shard=(rank, world), precision=runtime.precision)
        scored = model if ema is None else ema.module  # what best.pt and predict will use
        v_ade, v_fde = evaluate_ade_fde(scored, val_dev, device, shard=(rank, world))
        epochs_run += 1
        history.append({EPOCH: epoch, TRAIN_LOSS: loss, VAL_ADE: v_ade, VAL_FDE: v_fde,
                        LR: float(opt.param_groups[0]["lr"])})
        improved = v_ade < best_ade or select_last
        if improved:
            best_ade, best_epoch, bad = v_ade, epoch, 0
        else:
            bad += 1
        if timed_out or (epoch < cfg.epochs and deadline is not None
                         and any_rank(time.monotonic() > deadline, world)):
            stop = "max_minutes"  # (a cap passed after the last epoch ended nothing)
        elif bad >= cfg.patience:
            stop = "early_stopping"
        if writer:
            ck = Checkpoint(
                state_dict=cpu_state(scored), config=asdict(model_cfg), train_config=asdict(cfg), epoch=epoch,
                optimizer=opt.state_dict(), scheduler=sched.state_dict(), metrics=history, best_val_ade=best_ade,
                best_epoch=best_epoch, bad_epochs=bad, rng=rng_state(device), window=geometry,
                stop_reason=stop if stop != "epochs" or epoch == cfg.epochs else "running",
                train_state_dict=None if ema is None else cpu_state(model),
                ema=None if ema is None else cpu_state(ema))
            if improved or not (out / BEST).exists():  # a NaN val ADE never "improves"; keep a best.pt anyway
                save_checkpoint(ck, out / BEST)
            save_checkpoint(ck, out / LAST)
            _write_metrics(history, out, meta)
        if stop == "max_minutes":
            if writer:
                record["time_cap"] = time_cap(cfg, epoch, int(sched.last_epoch), total_steps)
                _write_text(json.dumps(record, indent=2, sort_keys=True) + "\n", out / CONFIG_FILE)
                print(f"warning: {out}: {time_cap_text(record['time_cap'])}; best.pt is epoch {best_epoch}"
                      + (" (the last trained)" if select_last else ""), file=sys.stderr)
            break
    return {"epochs_run": epochs_run, "epoch": history[-1][EPOCH] if history else start_epoch,
            "best_epoch": best_epoch, "best_val_ade": best_ade, "stop_reason": stop, "out": str(out)}
