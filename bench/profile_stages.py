"""Where the data path's time goes, HEAD against an earlier commit: cProfile of each stage, side by side.

    python bench/profile_stages.py --base 2ae2606 --recordings 6 --stages ingest,window

Each stage runs under cProfile (timed in process CPU seconds) as the tree's CLI with ``--workers 1`` (every
job in the profiled process; a pool would hide its workers' time), on the corpus of ``bench/pipeline_scale.py`` (``--recordings``
copies of one simulated 15-minute recording), trees exported and imported as ``bench/compare.py`` does.
Printed per stage: each tree's profiled CPU seconds and those inside the stage function (the rest is
imports and start-up), its functions with the largest own time (``--top``; project functions named by
module), then the project functions whose cumulative time differs most between the trees (same
qualified name in both) and those only HEAD has. cProfile's per-call overhead inflates Python-heavy code
(e.g. an import that parses docstrings) several times over; time such items without the profiler. The .prof files stay in
``WORKDIR/profile/<corpus>/<sha>/`` for ``python -m pstats`` or snakeviz.
"""

from __future__ import annotations

import argparse
import pstats
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare import STAGE_OUT, STAGES, _run, export_tree, head_tree, stage_commands  # noqa: E402
from pipeline_scale import build_corpus  # noqa: E402

PROJECT = ("model/", "pipeline/", "cli/", "viz/", "orchestrate/")
#: ``python -c`` program: run module argv[2] as __main__ with argv[3:] under cProfile timed in process CPU
#: seconds (wall-clock timing, cProfile's default, charges other processes' time on a shared machine to
#: whatever function was running), dump to argv[1]
_RUN_PROFILED = """
import cProfile, runpy, sys, time
out, mod = sys.argv[1], sys.argv[2]
sys.argv = [mod, *sys.argv[3:]]
prof = cProfile.Profile(time.process_time)
try:
    prof.runcall(runpy.run_module, mod, run_name="__main__", alter_sys=True)
except SystemExit as e:
    if e.code not in (0, None):
        raise
finally:
    prof.dump_stats(out)
"""


def _key(func: tuple[str, int, str], roots: list[str]) -> str:
    """'pipeline/window.py:_window_block' for project code, 'polars...:name' / '{built-in}' otherwise."""
    path, _, name = func
    for root in roots:
        if path.startswith(root):
            rel = path[len(root):].lstrip("/")
            return f"{rel.removeprefix('xtrack/')}:{name}"
    if "site-packages/" in path:
        path = path.split("site-packages/", 1)[1]
    return f"{path}:{name}"


def load(prof: Path, roots: list[str]) -> tuple[float, dict[str, tuple[float, float, int]]]:
    """(total s, {function: (cumulative s, own s, calls)}) of one profile, keys merged across trees."""
    st = pstats.Stats(str(prof))
    out: dict[str, tuple[float, float, int]] = {}
    for func, (_, nc, tt, ct, _) in st.stats.items():
        k = _key(func, roots)
        c, t, n = out.get(k, (0.0, 0.0, 0))
        out[k] = (c + ct, t + tt, n + nc)
    return st.total_tt, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True)
    ap.add_argument("--workdir", default="/tmp/xtrack-compare")
    ap.add_argument("--recordings", type=int, default=6)
    ap.add_argument("--minutes", type=float, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    trees = [head_tree(), export_tree(args.base, work / "trees")]
    corpus = build_corpus(work, args.recordings, args.minutes, args.seed)
    profs: dict[tuple[str, str], Path] = {}
    for tree in trees:
        # one folder per corpus and tree: a stage whose input is already there is not rerun, so outputs
        # of another corpus (an earlier --recordings) must never be taken as inputs
        wd = work / "profile" / corpus.name / tree.sha
        wd.mkdir(parents=True, exist_ok=True)
        cmds = stage_commands(corpus, wd, 1)
        for s in STAGES:  # the stages before the first profiled one still need their outputs
            if s not in stages and (wd / STAGE_OUT[s]).exists():
                continue
            (wd / STAGE_OUT[s]).unlink(missing_ok=True)
            prof = wd / f"{s}.prof"
            cmd = [sys.executable, "-c", _RUN_PROFILED, str(prof), tree.cli[2], *cmds[s]]
            wall, _, cpu = _run(cmd, tree.env(), wd, wd / f"{s}.log")
            print(f"# {tree.label} {s}: {wall:.1f} s wall, {cpu:.1f} s CPU (profiled)", file=sys.stderr, flush=True)
            profs[(tree.label, s)] = prof
    roots = [str(p) for t in trees for p in (t.root.resolve(), t.root, t.path) if p is not None]
    entry = {"ingest": "pipeline/ingest/__init__.py:ingest", "derive": "pipeline/derive.py:derive",
             "balance": "pipeline/balance.py:balance", "window": "pipeline/window.py:window"}
    for s in stages:
        print(f"\n## {s} ({args.recordings} recordings, --workers 1, cProfile in CPU seconds)\n")
        data = {t.label: load(profs[(t.label, s)], roots) for t in trees}
        print("| | " + " | ".join(t.label for t in trees) + " |\n|---|" + "---|" * len(trees))
        print("| profiled CPU s | " + " | ".join(f"{data[t.label][0]:.2f}" for t in trees) + " |")
        print(f"| in {entry[s]} | " + " | ".join(f"{data[t.label][1].get(entry[s], (0.0,))[0]:.2f}" for t in trees)
              + " |\n")
        for t in trees:
            funcs = data[t.label][1]
            print(f"### {t.label}: largest own time\n")
            print("| own s | cumulative s | calls | function |\n|---|---|---|---|")
            for k, (c, o, n) in sorted(funcs.items(), key=lambda kv: -kv[1][1])[: args.top]:
                print(f"| {o:.2f} | {c:.2f} | {n} | {k} |")
            print()
        (h_total, h), (b_total, b) = data[trees[0].label], data[trees[1].label]
        both = [k for k in h if k in b and k.startswith(PROJECT) and not k.endswith(":<module>")]
        diff = sorted(both, key=lambda k: -abs(h[k][0] - b[k][0]))[: args.top]
        only = sorted((k for k in h if k not in b and k.startswith(PROJECT) and not k.endswith(":<module>")),
                      key=lambda k: -h[k][0])[: args.top // 2]
        print(f"### project functions, cumulative CPU s: largest differences (HEAD {h_total:.2f} s, base "
              f"{b_total:.2f} s profiled)\n")
        print("| function | HEAD | base |\n|---|---|---|")
        for k in diff:
            print(f"| {k} | {h[k][0]:.2f} | {b[k][0]:.2f} |")
        for k in only:
            print(f"| {k} (HEAD only) | {h[k][0]:.2f} | - |")


if __name__ == "__main__":
    main()
