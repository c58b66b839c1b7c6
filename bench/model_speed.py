"""Model speed benchmark (synthetic windows, T_h = 16, T_f = 25, 9 slots, ~70 % valid neighbours).

Prints one ``# ...`` line naming the preset, device and batch sizes, then exactly
    train_samples_per_s: N      one optimiser step of ``xtrack train`` (forward, loss, backward, clipping,
                                the recipe's optimiser) at the preset's recipe batch size (or --batch-size)
    infer_scenarios_per_s: N    forward under torch.inference_mode, batch 1024
    infer_batch1_ms: N          forward latency of one scenario
With ``--device cuda`` the same three lines prefixed ``cuda_``, at batch sizes that fill a GPU: training
--gpu-train-batch (default 4096) and inference --gpu-infer-batch (default 32768) scenarios.
With ``--ddp N`` instead: ``[cuda_]ddpN_train_samples_per_s``, the samples/s of N data-parallel processes
(torchrun's engine, gloo on the CPU, NCCL on GPUs) training one model on a global batch of the train batch
size (each process its 1/N share), after ``[cuda_]train_samples_per_s`` of one process at that batch.
Each number is the best of several timed repetitions (the machine is shared; the best run is the least
disturbed one); the DDP figure takes the slowest process's time of each repetition.

Usage: python bench/model_speed.py [--preset x-track] [--threads N] [--reps 20] [--batch-size B]
                                   [--device cpu|cuda] [--precision fp32|bf16] [--ddp N]
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from xtrack.model.recipe import PRECISIONS
from xtrack.model.registry import build_model, preset, preset_names, recipe
from xtrack.model.training import autocast, make_optimizer, set_cuda_math, train_step
from xtrack.model.xnet import synthetic_batch

INFER_BATCH = 1024
GPU_TRAIN_BATCH = 4096
GPU_INFER_BATCH = 32768


def _best(fn, reps: int, warmup: int = 3, sync=lambda: None) -> float:
    for _ in range(warmup):
        fn()
    sync()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t)
    return best


def _setup(preset_name: str, device: torch.device, batch: int, seed: int = 1):
    """(model in train mode on ``device``, optimiser, its parameters, synthetic train batch on ``device``)."""
    torch.manual_seed(0)
    model = build_model(preset(preset_name)).to(device)
    r = recipe(preset_name)
    train_b = synthetic_batch(batch, seed=seed)
    model.fit_normalization(train_b)
    opt = make_optimizer(model, r.optimizer, r.lr, r.weight_decay)
    params = [p for p in model.parameters() if p.requires_grad]
    return model.train(), opt, params, train_b.to(device)


def measure_train(preset_name: str, device: torch.device, reps: int, batch: int, precision: str) -> float:
    """Training samples/s of one process."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    model, opt, params, train_b = _setup(preset_name, device, batch)
    clip = recipe(preset_name).grad_clip
    return batch / _best(lambda: train_step(model, opt, train_b, params, clip, precision=precision), reps, sync=sync)


def measure(preset_name: str, device: torch.device, reps: int, train_batch: int, infer_batch: int,
            precision: str) -> dict[str, float]:
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    train_sps = measure_train(preset_name, device, reps, train_batch, precision)
    model = _setup(preset_name, device, train_batch)[0].eval()
    big = synthetic_batch(infer_batch, seed=2).to(device)
    one = synthetic_batch(1, seed=3).to(device)
    with torch.inference_mode(), autocast(precision, device):
        t_big = _best(lambda: model(big), max(3, reps // 4), sync=sync)
        t_one = _best(lambda: model(one), reps * 5, sync=sync)
    return {"train_samples_per_s": train_sps, "infer_scenarios_per_s": infer_batch / t_big,
            "infer_batch1_ms": t_one * 1e3}


def _ddp_worker(preset_name: str, device_kind: str, reps: int, global_batch: int, precision: str,
                threads: int) -> float:
    """One process of the --ddp measurement: the best over ``reps`` of the slowest rank's step time, s."""
    import torch.distributed as dist

    from xtrack.pipeline.distributed import process_group, worker_env, wrap

    if threads:
        torch.set_num_threads(threads)
    set_cuda_math(precision)
    worker = worker_env()
    device = torch.device("cuda", worker.local_rank) if device_kind == "cuda" else torch.device("cpu")
    with process_group(worker, device):
        share = global_batch // worker.world
        # the same model and global batch on every rank (seeded); each rank trains on its own rows
        model, opt, params, full = _setup(preset_name, device, global_batch)
        mb = full.index(slice(worker.rank * share, (worker.rank + 1) * share))
        ddp = wrap(model, mb.index(slice(0, 2)), precision)
        clip = recipe(preset_name).grad_clip
        sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

        def step():
            train_step(model, opt, mb, params, clip, loss_fn=ddp)

        for _ in range(3):
            step()
        best = float("inf")
        for _ in range(reps):
            dist.barrier()
            t = time.perf_counter()
            step()
            sync()
            dt = torch.tensor([time.perf_counter() - t], dtype=torch.float64, device=device)
            dist.all_reduce(dt, op=dist.ReduceOp.MAX)
            best = min(best, float(dt))
        return best


def measure_ddp(nproc: int, preset_name: str, device: torch.device, reps: int, global_batch: int,
                precision: str, threads: int) -> float:
    """Global training samples/s of ``nproc`` local processes under torchrun's elastic agent."""
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    config = LaunchConfig(min_nodes=1, max_nodes=1, nproc_per_node=nproc, rdzv_backend="c10d",
                          rdzv_endpoint="localhost:0", run_id=f"bench-{os.getpid()}", max_restarts=0)
    times = elastic_launch(config, _ddp_worker)(preset_name, device.type, reps, global_batch, precision, threads)
    return global_batch / times[0]


def _print(prefix: str, results: dict[str, float]) -> None:
    for key, val in results.items():
        print(f"{prefix}{key}: {val:.2f}" if key.endswith("_ms") else f"{prefix}{key}: {val:.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="x-track", choices=preset_names())
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0: torch's default)")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=None,
                    help="training batch (default: the preset's recipe on the CPU, --gpu-train-batch on CUDA)")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--precision", default="fp32", choices=PRECISIONS)
    ap.add_argument("--gpu-train-batch", type=int, default=GPU_TRAIN_BATCH)
    ap.add_argument("--gpu-infer-batch", type=int, default=GPU_INFER_BATCH)
    ap.add_argument("--ddp", type=int, default=0, help="also time N data-parallel processes")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    set_cuda_math(args.precision)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available on this machine")
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    train_batch = args.batch_size or (args.gpu_train_batch if cuda else recipe(args.preset).batch_size)
    infer_batch = args.gpu_infer_batch if cuda else INFER_BATCH
    prefix = "cuda_" if cuda else ""
    name = torch.cuda.get_device_name(device) if cuda else f"cpu, {torch.get_num_threads()} thread(s)"
    print(f"# {args.preset} on {name}, {args.precision}: train batch {train_batch}"
          f"{'' if args.batch_size or cuda else ' (recipe)'}, inference batch {infer_batch} and 1"
          + (f"; ddp {args.ddp} processes x {args.threads or 'default'} thread(s)" if args.ddp else ""))
    if args.ddp:
        if train_batch % args.ddp:
            raise SystemExit(f"train batch {train_batch} is not divisible by --ddp {args.ddp}")
        _print(prefix, {"train_samples_per_s": measure_train(args.preset, device, args.reps, train_batch,
                                                             args.precision)})
        sps = measure_ddp(args.ddp, args.preset, device, args.reps, train_batch, args.precision, args.threads)
        _print(prefix, {f"ddp{args.ddp}_train_samples_per_s": sps})
        return
    _print(prefix, measure(args.preset, device, args.reps, train_batch, infer_batch, args.precision))


if __name__ == "__main__":
    main()
