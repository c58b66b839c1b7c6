"""What each model speed change gave: the old and the new implementation of one part, in one process.

    python bench/model_parts.py --base d9c6c66            # 1 thread, CPU seconds, best of --reps

Each line times the part as it was at ``--base`` (its module file loaded from a ``git archive`` of the commit,
see ``bench/compare.py``; for changes inside a larger module the old call is restated here) against HEAD's,
alternately (old, new, old, new, ...), and prints the best CPU time of each and new / old. Inputs are the
sizes the benchmarks meet: 201 encoder rows = 32 synthetic windows' valid slots (training), 6,768 = 1,024
windows' (inference), 9 = one window's.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import export_tree  # noqa: E402


def _old_module(src: Path, rel: str, name: str):
    spec = importlib.util.spec_from_file_location(name, src / rel)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def ab(label: str, old, new, reps: int) -> None:
    best = {"old": float("inf"), "new": float("inf")}
    for f in (old, new):  # warm-up
        f()
    for _ in range(reps):
        for k, f in (("old", old), ("new", new)):
            t = time.process_time()
            f()
            best[k] = min(best[k], time.process_time() - t)
    o, n = best["old"] * 1e3, best["new"] * 1e3
    print(f"| {label} | {o:.3f} | {n:.3f} | {n / o:.2f}x |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default="d9c6c66")
    ap.add_argument("--workdir", default="/tmp/xtrack-compare")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    src = export_tree(args.base, Path(args.workdir) / "trees").root
    old_slstm = _old_module(src, "model/slstm.py", "old_slstm")
    old_inter = _old_module(src, "model/interaction.py", "old_interaction")
    old_kin = _old_module(src, "model/kinematic.py", "old_kinematic")
    from torch.nn import functional as F

    from xtrack.model.base import lstm_repeated, run_rnn
    from xtrack.model.interaction import StarGAT
    from xtrack.model.kinematic import rollout
    from xtrack.model.registry import build_model, preset, recipe
    from xtrack.model.slstm import SLSTM
    from xtrack.model.training import make_optimizer
    from xtrack.model.xnet import synthetic_batch

    r = args.reps
    print(f"# {args.base} vs HEAD, {torch.get_num_threads()} thread(s), CPU ms, best of {r}\n")
    print("| part | old ms | new ms | new / old |\n|---|---|---|---|")
    torch.manual_seed(0)
    new, old = SLSTM(32, 64), old_slstm.SLSTM(32, 64)
    old.load_state_dict(new.state_dict())
    x = torch.randn(201, 16, 32, requires_grad=True)
    ab("sLSTM encoder forward + backward, 201 rows x 16 steps",
       lambda: old(x, sequence=False)[1].sum().backward(), lambda: new(x, sequence=False)[1].sum().backward(), r)
    xd = torch.randn(32, 1, 128, requires_grad=True)
    new_d, old_d = SLSTM(128, 128), old_slstm.SLSTM(128, 128)
    old_d.load_state_dict(new_d.state_dict())
    ab("sLSTM decoder (repeated input) forward + backward, 32 x 25 steps",
       lambda: old_d(xd, steps=25)[0].sum().backward(), lambda: new_d(xd, steps=25)[0].sum().backward(), r)
    with torch.inference_mode():
        xb, x9 = torch.randn(6768, 16, 32), torch.randn(9, 16, 32)
        ab("sLSTM encoder inference, 6,768 rows (fused path)", lambda: old(xb, sequence=False),
           lambda: new(xb, sequence=False), max(3, r // 6))
        ab("sLSTM encoder inference, 9 rows", lambda: old(x9, sequence=False), lambda: new(x9, sequence=False), r * 10)
    gat, ogat = StarGAT(64, 16, 4, 64), old_inter.StarGAT(64, 16, 4, 64)
    ogat.load_state_dict(gat.state_dict())
    h = torch.randn(32, 9, 64, requires_grad=True)
    valid = torch.rand(32, 9) < 0.7
    valid[:, 0] = True
    ab("StarGAT forward + backward, batch 32 (old: PyG; new: dense)",
       lambda: ogat(h, valid)[0].sum().backward(), lambda: gat(h, valid)[0].sum().backward(), r)
    with torch.inference_mode():
        for B, n in ((1, r * 10), (1024, max(3, r // 3))):
            hb = torch.randn(B, 9, 64)
            vb = torch.rand(B, 9) < 0.7
            vb[:, 0] = True
            ab(f"StarGAT inference, batch {B} (dense both)", lambda hb=hb, vb=vb: ogat(hb, vb),
               lambda hb=hb, vb=vb: gat(hb, vb), n)
    u = torch.randn(1, 25, 2)
    init = torch.tensor([[0.0, 0.0, 20.0, 0.01]])
    ab("kinematic rollout, batch 1", lambda: old_kin.rollout(u, init, 0.2), lambda: rollout(u, init, 0.2), r * 10)
    for name in ("x-track", "x-track-ctx"):
        rc = recipe(name)
        model = build_model(preset(name))
        b = synthetic_batch(rc.batch_size, seed=1)
        model.fit_normalization(b)
        model.loss(model(b), b)[0].backward()
        params = [p for p in model.parameters() if p.requires_grad]
        if rc.optimizer == "adam":
            o = torch.optim.Adam(params, lr=rc.lr, weight_decay=rc.weight_decay)
        else:
            o = torch.optim.AdamW([{"params": [p for p in params if p.ndim >= 2], "weight_decay": rc.weight_decay},
                                   {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}], lr=rc.lr)
        ab(f"{name} optimiser step ({rc.optimizer}; new: fused)", o.step,
           make_optimizer(model, rc.optimizer, rc.lr, rc.weight_decay).step, r)
    with torch.inference_mode():
        for B in (128, 1024):
            lstm = torch.nn.LSTM(128, 128, batch_first=True)
            ctx = torch.randn(B, 128)
            ab(f"LSTM decoder, repeated input, batch {B} x 25 steps (old: nn.LSTM; new: lstm_repeated)",
               lambda lstm=lstm, ctx=ctx: run_rnn(lstm, ctx[:, None].expand(-1, 25, -1)),
               lambda lstm=lstm, ctx=ctx: lstm_repeated(lstm, ctx, 25), max(3, r // 3))
        enc_b, enc_t = torch.nn.LSTM(64, 64, batch_first=True), torch.nn.LSTM(64, 64)
        enc_t.load_state_dict(enc_b.state_dict())
        xe = torch.randn(6768, 16, 64)
        xe_t = xe.transpose(0, 1).contiguous()
        ab("x-track-ctx encoder LSTM, 6,768 rows (old: batch-first; new: time-major input)",
           lambda: enc_b(xe), lambda: enc_t(xe_t), max(3, r // 6))
        lin, role = torch.nn.Linear(15, 64), torch.randn(9, 64)
        feats = torch.randn(6768, 16, 15)
        rows = torch.arange(6768)

        def inp_old():
            return F.gelu(lin(feats) + role.repeat(752, 1).index_select(0, rows)[:, None, :])

        def inp_new():
            bias = (lin.bias + role.index_select(0, rows % 9))[None]
            return F.gelu(torch.baddbmm(bias, feats.transpose(0, 1), lin.weight.t().expand(16, -1, -1)))

        ab("x-track-ctx input projection + role + GELU, 6,768 rows", inp_old, inp_new, max(3, r // 6))


if __name__ == "__main__":
    main()
