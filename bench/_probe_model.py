"""One model-speed measurement of one source tree (run by ``bench/compare.py``; not meant to be run by hand).

Runs in a fresh process whose import path holds only the tree under test (``--root``): the tree's own
registry builds the preset and its ``make_optimizer`` the optimiser (plain Adam / AdamW for trees without
one), the batch comes from a file (the same tensors for every tree), and the training step is defined
here, once, so that every tree is timed doing the same work: zero_grad, forward, the model's own loss,
backward, optional gradient clipping, optimiser step.

Prints one JSON object: per measurement the best wall time and the best CPU time (process CPU seconds,
all threads) over the timed repetitions, and the module file the registry came from (so the caller can
check that the tree under test, not another checkout, was imported).

Usage: python _probe_model.py --layout old|new --root DIR --batch FILE --preset NAME --train-batch B
       --optimizer adam|adamw --lr LR --weight-decay WD --grad-clip C --threads N --reps R
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import time

import torch


def _best(fn, reps: int, warmup: int = 3) -> tuple[float, float]:
    """(best wall s, best CPU s) of one call of ``fn`` over ``reps`` timed calls after ``warmup``."""
    for _ in range(warmup):
        fn()
    wall = cpu = float("inf")
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t)
        cpu = min(cpu, time.process_time() - c)
    return wall, cpu


def _optimizer(model: torch.nn.Module, kind: str, lr: float, wd: float) -> torch.optim.Optimizer:
    """The optimiser of the HEAD recipe (``model.training.make_optimizer``'s rule, restated so that old
    trees without it are timed with the same optimiser)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if kind == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=wd)
    decay = [p for p in params if p.ndim >= 2]
    rest = [p for p in params if p.ndim < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": wd}, {"params": rest, "weight_decay": 0.0}], lr=lr)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layout", choices=("old", "new"), required=True)
    ap.add_argument("--root", required=True)
    ap.add_argument("--batch", required=True)
    ap.add_argument("--preset", required=True)
    ap.add_argument("--train-batch", type=int, required=True)
    ap.add_argument("--infer-batch", type=int, default=1024)
    ap.add_argument("--optimizer", default="adam")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weight-decay", type=float, default=0.0)
    ap.add_argument("--grad-clip", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    pkg = "xtrack.model" if args.layout == "new" else "model"
    registry = importlib.import_module(f"{pkg}.registry")
    batch_mod = importlib.import_module(f"{pkg}.batch")
    if args.preset not in registry.preset_names():
        print(json.dumps({"missing": args.preset, "registry": registry.__file__}))
        return
    saved = torch.load(args.batch, weights_only=True)
    names = {f.name for f in dataclasses.fields(batch_mod.WindowBatch)} - {"dt_s"}
    full = batch_mod.WindowBatch(**{k: v for k, v in saved["tensors"].items() if k in names}, dt_s=saved["dt_s"])

    def rows(n: int):
        # optional fields (None in the synthetic windows, e.g. fut_mask) stay None
        return batch_mod.WindowBatch(**{k: None if getattr(full, k) is None else getattr(full, k)[:n]
                                        for k in names}, dt_s=full.dt_s)

    torch.manual_seed(0)
    model = registry.build_model(registry.preset(args.preset))
    train_b = rows(args.train_batch)
    model.fit_normalization(train_b)
    # the tree's own optimiser construction where it has one (how ``xtrack train`` of that tree steps);
    # trees from before model.training.make_optimizer trained with plain torch.optim.Adam
    make = getattr(importlib.import_module(f"{pkg}.training"), "make_optimizer", _optimizer)
    opt = make(model, args.optimizer, args.lr, args.weight_decay)
    params = [p for p in model.parameters() if p.requires_grad]

    def step():
        opt.zero_grad(set_to_none=True)
        loss = model.loss(model(train_b), train_b)[0]
        loss.backward()
        if args.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, args.grad_clip)
        opt.step()

    model.train()
    train = _best(step, args.reps)
    model.eval()
    big, one = rows(args.infer_batch), rows(1)
    with torch.inference_mode():
        infer = _best(lambda: model(big), max(3, args.reps // 4))
        b1 = _best(lambda: model(one), args.reps * 5)
    print(json.dumps({
        "registry": registry.__file__,
        "threads": torch.get_num_threads(),
        "train_samples_per_s": args.train_batch / train[0],
        "train_cpu_ms_per_step": train[1] * 1e3,
        "infer_scenarios_per_s": args.infer_batch / infer[0],
        "infer_cpu_ms_per_batch": infer[1] * 1e3,
        "infer_batch1_ms": b1[0] * 1e3,
        "infer_batch1_cpu_ms": b1[1] * 1e3,
    }))


if __name__ == "__main__":
    main()
