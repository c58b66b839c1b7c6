"""Data-parallel training processes, on torch's own engine: the process group of a ``torchrun`` worker, the
``DistributedDataParallel`` wrapper, and the launcher behind ``xtrack train --nproc N``.

``xtrack train ... --nproc N`` is ``torchrun --standalone --nproc-per-node N -m xtrack.cli.main train ...``
run in-process (``torch.distributed.run``'s own argument parser and config, started through
``torch.distributed.launcher.elastic_launch``). A worker is any process torchrun started: it finds RANK,
WORLD_SIZE and LOCAL_RANK in its environment (:func:`worker_env`), so several nodes are trained with torchrun
directly (``--nnodes / --rdzv-endpoint``, see the README). Backend: NCCL when every process of a node has
a GPU of its own, gloo otherwise (CPU training; several processes sharing one GPU).

When a process dies, torchrun's agent stops the others and the launcher prints one line naming it; a
process whose collective failed meanwhile waits to be stopped rather than print a secondary traceback.
Bad input: every process finds it, rank 0 prints it, all exit 2.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import os
import signal
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from xtrack.model.batch import WindowBatch
from xtrack.model.training import TrainingLoss, model_loss
from xtrack.pipeline.errors import REPORT_GRACE_S, InputError

#: environment variables torchrun sets in every worker
WORKER_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
class LaunchFailed(Exception):
    """The job ended because a worker failed; ``str()`` is one line naming it; ``code`` the exit code."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Worker:
    """rank: global rank; world: number of processes of the job; local_rank: index on this node;
    local_world: processes on this node."""

    rank: int
    world: int
    local_rank: int
    local_world: int


def worker_env() -> Worker | None:
    """This process's place in a torchrun job, or None when torchrun did not start it."""
    if not all(k in os.environ for k in WORKER_ENV):
        return None
    world = int(os.environ["WORLD_SIZE"])
    return Worker(int(os.environ["RANK"]), world, int(os.environ["LOCAL_RANK"]),
                  int(os.environ.get("LOCAL_WORLD_SIZE", world)))


def backend(device: torch.device, worker: Worker) -> str:
    """NCCL for one GPU per process, gloo otherwise (NCCL refuses two ranks on one GPU)."""
    if device.type == "cuda" and worker.local_world <= torch.cuda.device_count():
        return "nccl"
    return "gloo"


@contextlib.contextmanager
def process_group(worker: Worker | None, device: torch.device) -> Iterator[None]:
    """Join the job's default process group for the block (nothing without a worker, or when the caller
    already initialised one)."""
    if worker is None:
        yield
        return
    own = not dist.is_initialized()
    if worker.world > 1:
        # the agent stops the others with SIGTERM when one dies: unwind (temporary checkpoint files are
        # removed, the progress bar is cleared) instead of dying mid-statement
        signal.signal(signal.SIGTERM, _exit_on_sigterm)
    if own:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        be = backend(device, worker)
        # NCCL told its device up front: collectives (the barrier too) need not guess it
        dist.init_process_group(be, **({"device_id": device} if be == "nccl" else {}))
    try:
        yield
        dist.barrier()  # rank 0 has written its last files before any process reports success
    except InputError:
        raise  # every process validated the same inputs; rank 0 reports
    except Exception:
        # When another process died, this one's next collective fails here; torchrun's agent is about to
        # stop this process (SIGTERM) and the launcher names the one that died. Waiting for that keeps a
        # secondary traceback off the console; an error of this process's own is raised after the wait.
        if worker.world > 1:
            time.sleep(REPORT_GRACE_S)
        raise
    finally:
        if own:
            dist.destroy_process_group()


def _exit_on_sigterm(signum: int, frame) -> None:
    raise SystemExit(128 + signum)


def _has_unused_parameters(model: torch.nn.Module, probe: WindowBatch, precision: str) -> bool:
    """Whether a loss on ``probe`` leaves a trainable parameter out (DDP must then look for unused ones
    every step). Models with a loss schedule (``set_epoch``: CS-LSTM trains its maneuver heads only after
    MSE pre-training) count as having some. Eval mode: no dropout draws, no step counters."""
    if hasattr(model, "set_epoch"):
        return True
    params = [p for p in model.parameters() if p.requires_grad]
    was = model.training
    model.eval()
    try:
        with torch.enable_grad():
            grads = torch.autograd.grad(model_loss(model, probe, precision), params, allow_unused=True)
    finally:
        model.train(was)
    return any(g is None for g in grads)


def wrap(model: torch.nn.Module, probe: WindowBatch, precision: str = "fp32") -> torch.nn.Module:
    """``DistributedDataParallel`` around ``TrainingLoss(model)`` (model already on its device): calling it
    on a batch gives the loss, whose backward averages the gradients over the processes. Rank 0's weights
    and buffers are broadcast once here. The batch is on the device already, so DDP is given no device ids
    (it would otherwise copy the inputs); buffers are fixed input statistics, not re-broadcast per step."""
    from torch.nn.parallel import DistributedDataParallel

    unused = _has_unused_parameters(model, probe, precision)
    # torch >= 2.13 renamed the per-forward buffer sync (both keep the broadcast at construction)
    no_sync = ({"forward_sync_buffers": False}
               if "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters
               else {"broadcast_buffers": False})
    return DistributedDataParallel(TrainingLoss(model, precision), find_unused_parameters=unused, **no_sync)


def seed_rank(seed: int, epoch: int, rank: int) -> None:
    """Reseed this rank's torch generators for ``epoch`` (dropout masks: each rank draws its own, and a
    resumed run draws as an uninterrupted one without carrying every rank's generator state)."""
    torch.manual_seed((seed * 1_000_003 + epoch) * 1_009 + rank)


@contextlib.contextmanager
def _quiet_elastic() -> Iterator[None]:
    """torchrun's agent logs its own banners and tracebacks; the launcher prints one line instead."""
    loggers = [logging.getLogger(n) for n in list(logging.root.manager.loggerDict)
               if n.startswith("torch.distributed")] + [logging.getLogger("torch.distributed")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


def _describe(failures: dict, out: Path | None) -> LaunchFailed:
    """One line naming the process that ended the job (a worker that died, not the ones stopped after it)."""
    if 0 in failures and failures[0].exitcode == 2:
        return LaunchFailed("", code=2)  # bad input: rank 0 printed it (the others may not have got there)
    fs = sorted(failures.items(), key=lambda kv: (kv[1].timestamp, kv[0]))
    # what the agent does to the others: SIGTERM (128 + 15 where the process unwound on it) or SIGINT
    stopped = (-signal.SIGTERM, 128 + signal.SIGTERM, -signal.SIGINT)
    rank, f = next(((r, f) for r, f in fs if f.exitcode not in stopped), fs[0])
    how = (f"was killed by {f.signal_name()}" if f.exitcode < 0 else f"exited with code {f.exitcode}")
    msg = f"training process rank {rank} (pid {f.pid}) {how}; all {len(failures) or 'its'} process(es) stopped"
    if out is not None and (out / "last.pt").is_file():
        msg += f"; continue from the last checkpoint with --resume (run {out})"
    return LaunchFailed(msg)


def train_args(windows: Path, out: Path, opts: dict, precision: str, resume: bool,
               allow_other_data: bool) -> list[str]:
    """The ``xtrack train`` command line every worker runs: ``opts`` (field name -> value of the options the
    user gave, as ``--field-name value``) and the flags, the same run directory and windows."""
    args = ["train", str(windows), "--out", str(out), "--precision", precision]
    for k, v in opts.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    return args + ["--resume"] * resume + ["--allow-other-data"] * allow_other_data


def launch_train(nproc: int, windows: Path, out: Path, opts: dict, precision: str, resume: bool,
                 allow_other_data: bool) -> None:
    """``xtrack train`` with the same options in ``nproc`` processes under torchrun (:func:`train_args`,
    :func:`launch`). InputError from a process torchrun started (its ``--nproc-per-node`` sets the count)."""
    if worker_env() is not None:
        raise InputError("--nproc", "this process was started by torchrun already; its --nproc-per-node sets "
                         "the number of processes")
    launch(nproc, train_args(windows, out, opts, precision, resume, allow_other_data), out)


def launch(nproc: int, module_args: list[str], out: Path | None = None) -> None:
    """Run ``python -m xtrack.cli.main *module_args`` in ``nproc`` processes on this node under torchrun's
    elastic agent (standalone rendezvous on a free local port, no restarts) and wait for them.

    Raises LaunchFailed (one-line message; ``out``: the run directory the message points --resume at)
    when a process fails: the agent then stops the others.
    """
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import elastic_launch
    from torch.distributed.run import config_from_args, get_args_parser

    argv = ["--nnodes", "1", "--nproc-per-node", str(nproc), "--rdzv-backend", "c10d",
            "--rdzv-endpoint", "localhost:0", "--rdzv-id", str(uuid.uuid4()), "--max-restarts", "0",
            "-m", "xtrack.cli.main", *module_args]
    with _quiet_elastic():
        config, cmd, cmd_args = config_from_args(get_args_parser().parse_args(argv))
        try:
            elastic_launch(config, cmd)(*cmd_args)
        except ChildFailedError as e:
            raise _describe(e.failures, out) from None
        except SignalException as e:
            raise LaunchFailed(f"interrupted ({e.sigval.name}); all processes stopped", code=130) from None
