"""HEAD against earlier commits, side by side on this machine, in one run: model speed and the data path.

Every figure on these shared machines moves with the other load, so this script never reports a time on its
own: it runs the working tree (HEAD) and each ``--base`` commit alternately (ABBA... order), several rounds,
keeps the best of each, and prints the ratios.

    python bench/compare.py --base 2ae2606 --base d9c6c66              # model and data path
    python bench/compare.py --base 2ae2606 --what model --rounds 5 --threads 1
    python bench/compare.py --base 2ae2606 --what data --recordings 12

How an earlier commit is run: ``git archive`` of the commit into ``<cache>/<sha>/src`` (outside the
repository; nothing in this checkout or its git metadata changes), imported through ``PYTHONPATH`` from
there. A commit whose pyproject maps its folders into the ``xtrack`` package (``[tool.setuptools]
package-dir``) gets a staging folder ``<cache>/<sha>/stage/xtrack`` of symbolic links that reproduces that
mapping; older commits (top-level ``model``, ``pipeline``, ``cli`` packages) are imported from ``src``
directly. Every process runs from a scratch directory (no checkout on its path but the tree under test),
and each model probe reports the file its registry was imported from; the run stops if that is not the
tree it should be. The same virtual environment (torch, polars, ...) serves every tree, so only the
project's code differs.

Model (``--what model``): per preset (``--presets``, default x-track and x-track-ctx) and tree, one fresh
process (``bench/_probe_model.py``) times one training step (forward, the model's loss, backward, the
HEAD recipe's clipping and optimiser, at the recipe's batch size), inference at batch 1024 and batch-1
latency under ``torch.inference_mode``, on the same synthetic windows (written once by HEAD's
``synthetic_batch``) for every tree. A preset a commit does not have is reported as missing there.

Data path (``--what data``): the highD-sized corpus of ``bench/pipeline_scale.py`` (one simulated 15-minute
recording under ``--recordings`` ids), each stage (ingest, derive, balance, window) as its own process of
each tree's CLI with ``--workers``, into a work folder per tree; plus the one-query polars reference
(:func:`polars_reference`: every tracks CSV scanned, joined with its tracksMeta, ingest's column mapping,
one Parquet written) in a process of its own.

Printed per figure: every run, the best (highest rate / lowest time), and HEAD's best divided by each
base's best. Wall times and CPU seconds (user + system of the process and its children) are both shown:
on a loaded machine the CPU seconds move much less than the wall times. ``--json FILE`` keeps every run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH = Path(__file__).resolve().parent
PROBE = BENCH / "_probe_model.py"
STAGES = ("ingest", "derive", "balance", "window")


@dataclass
class Tree:
    """One source tree under test: ``root`` its files, ``path`` what goes on PYTHONPATH (None: the
    virtual environment's editable install, i.e. this checkout), ``layout`` "new" (the ``xtrack`` package)
    or "old" (top-level ``model``, ``pipeline``, ``cli``)."""

    label: str
    sha: str
    root: Path
    layout: str
    path: Path | None = None
    results: dict = field(default_factory=dict)

    @property
    def cli(self) -> list[str]:
        return [sys.executable, "-m", "xtrack.cli.main" if self.layout == "new" else "cli.main"]

    def env(self, extra: dict | None = None) -> dict:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        if self.path is not None:
            env["PYTHONPATH"] = str(self.path)
        return env | (extra or {})


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout.strip()


def _layout(root: Path) -> tuple[str, dict[str, str]]:
    """("new", package-dir mapping) when the tree's pyproject maps folders into ``xtrack``, else ("old", {})."""
    text = (root / "pyproject.toml").read_text()
    try:
        import tomllib  # Python >= 3.11
    except ImportError:  # 3.10: the one-line inline table this project writes
        found = re.search(r"^package-dir\s*=\s*\{(.*)\}\s*$", text, re.M)
        mapping = dict(re.findall(r'"([^"]+)"\s*=\s*"([^"]+)"', found.group(1))) if found else {}
    else:
        mapping = tomllib.loads(text).get("tool", {}).get("setuptools", {}).get("package-dir", {})
    return ("new", mapping) if "xtrack" in mapping else ("old", {})


def head_tree() -> Tree:
    sha = _git("rev-parse", "--short", "HEAD")
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no"))
    return Tree(f"HEAD {sha}{' +changes' if dirty else ''}", sha, REPO, _layout(REPO)[0])


def export_tree(rev: str, cache: Path) -> Tree:
    """The commit ``rev`` exported to ``cache`` (once; reused while ``.complete`` is there)."""
    sha = _git("rev-parse", "--verify", f"{rev}^{{commit}}")
    base = cache / sha
    src = base / "src"
    if not (base / ".complete").exists():
        shutil.rmtree(base, ignore_errors=True)
        src.mkdir(parents=True)
        data = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", sha], check=True,
                              capture_output=True).stdout
        tar = base / "src.tar"
        tar.write_bytes(data)
        with tarfile.open(tar) as t:
            t.extractall(src, filter="data")
        tar.unlink()
        layout, mapping = _layout(src)
        if layout == "new":
            _stage(src, base / "stage", mapping)
        (base / ".complete").write_text(sha + "\n")
    layout, _ = _layout(src)
    return Tree(f"{rev} ({sha[:7]})", sha[:7], src, layout, base / "stage" if layout == "new" else src)


def _stage(src: Path, stage: Path, mapping: dict[str, str]) -> None:
    """``stage/xtrack/...`` reproducing the pyproject's package-dir mapping with symbolic links."""
    top = stage / "xtrack"
    top.mkdir(parents=True)
    for child in (src / mapping["xtrack"]).iterdir():
        (top / child.name).symlink_to(child)
    for pkg, folder in mapping.items():
        if pkg == "xtrack":
            continue
        parts = pkg.split(".")[1:]
        link = top.joinpath(*parts)
        if link.is_symlink() or link.exists():
            link.unlink() if link.is_symlink() else shutil.rmtree(link)
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(src / folder)


def _check_origin(tree: Tree, module_file: str) -> None:
    """Stop unless ``module_file`` belongs to ``tree`` (a staged tree's files resolve into its src)."""
    real = Path(module_file).resolve()
    if not real.is_relative_to(tree.root.resolve()):
        sys.exit(f"compare: {tree.label} imported {real}, which is not in {tree.root}: refusing to report")


# ---------------------------------------------------------------------------------------------------- model
MODEL_KEYS = {  # key -> (label, higher is better)
    "train_samples_per_s": ("train samples/s", True),
    "infer_scenarios_per_s": ("inference scenarios/s (batch 1024)", True),
    "infer_batch1_ms": ("batch-1 latency ms", False),
    "train_cpu_ms_per_step": ("train CPU ms per step", False),
    "infer_cpu_ms_per_batch": ("inference CPU ms per batch of 1024", False),
    "infer_batch1_cpu_ms": ("batch-1 CPU ms", False),
}


def write_batch(path: Path, n: int) -> None:
    """The synthetic windows every tree is timed on (HEAD's ``synthetic_batch``, fixed seed)."""
    import torch

    from xtrack.model.batch import TENSOR_FIELDS
    from xtrack.model.xnet import synthetic_batch

    b = synthetic_batch(n, seed=2)
    torch.save({"tensors": {f: getattr(b, f) for f in TENSOR_FIELDS}, "dt_s": b.dt_s}, path)


def run_model_probe(tree: Tree, preset: str, batch_file: Path, scratch: Path, threads: int, reps: int) -> dict:
    from xtrack.model.registry import recipe

    r = recipe(preset)
    cmd = [sys.executable, str(PROBE), "--layout", tree.layout, "--root", str(tree.root), "--batch",
           str(batch_file), "--preset", preset, "--train-batch", str(r.batch_size), "--optimizer", r.optimizer,
           "--lr", str(r.lr), "--weight-decay", str(r.weight_decay), "--grad-clip", str(r.grad_clip),
           "--threads", str(threads), "--reps", str(reps)]
    out = subprocess.run(cmd, cwd=scratch, env=tree.env(), check=True, capture_output=True, text=True).stdout
    res = json.loads(out.strip().splitlines()[-1])
    _check_origin(tree, res["registry"])
    return res


def compare_model(trees: list[Tree], presets: list[str], rounds: int, threads: int, reps: int,
                  scratch: Path) -> None:
    batch_file = scratch / "windows.pt"
    write_batch(batch_file, 1024)
    for rnd in range(rounds):
        for preset in presets:
            order = trees if rnd % 2 == 0 else trees[::-1]
            for tree in order:
                res = run_model_probe(tree, preset, batch_file, scratch, threads, reps)
                runs = tree.results.setdefault("model", {}).setdefault(preset, [])
                runs.append(res)
                shown = "missing" if "missing" in res else (
                    f"{res['train_samples_per_s']:.0f} / {res['infer_scenarios_per_s']:.0f} / "
                    f"{res['infer_batch1_ms']:.2f} ms")
                print(f"# round {rnd + 1} {preset} {tree.label}: {shown}", file=sys.stderr, flush=True)


def report_model(trees: list[Tree], presets: list[str]) -> None:
    head, bases = trees[0], trees[1:]
    print("\n## model (best of the rounds; ratio = HEAD / base, > 1 is faster for rates, < 1 for times)\n")
    for preset in presets:
        print(f"### {preset}\n")
        hdr = ["figure", head.label] + [b.label for b in bases] + [f"HEAD / {b.label}" for b in bases]
        print("| " + " | ".join(hdr) + " |")
        print("|" + "---|" * len(hdr))
        for key, (label, higher) in MODEL_KEYS.items():
            bests = []
            for t in trees:
                vals = [r[key] for r in t.results["model"][preset] if key in r]
                bests.append((max(vals) if higher else min(vals)) if vals else None)
            cells = [label] + [_fmt(b) for b in bests]
            cells += ["-" if b is None or bests[0] is None else f"{bests[0] / b:.2f}x" for b in bests[1:]]
            print("| " + " | ".join(cells) + " |")
        missing = [t.label for t in trees if any("missing" in r for r in t.results["model"][preset])]
        if missing:
            print(f"\n{preset} does not exist in: {', '.join(missing)}")
        print()


def _fmt(v) -> str:
    if v is None:
        return "-"
    return f"{v:.2f}" if v < 100 else f"{v:.0f}"


# ---------------------------------------------------------------------------------------------------- data
def _run(cmd: list[str], env: dict, cwd: Path, log: Path) -> tuple[float, float, float]:
    """(wall s, peak RSS GiB, CPU s) of ``cmd`` and its waited-for children; its output goes to ``log``."""
    with open(log, "w") as f:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=f, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
    if os.waitstatus_to_exitcode(status) != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-10:])
        sys.exit(f"compare: failed ({os.waitstatus_to_exitcode(status)}): {' '.join(cmd)}\n{tail}")
    return wall, ru.ru_maxrss / 1024**2, ru.ru_utime + ru.ru_stime


def stage_commands(corpus: Path, work: Path, workers: int) -> dict[str, list[str]]:
    w = ["--workers", str(workers)]
    tracks, derived, scen, win = (work / n for n in ("tracks.parquet", "derived.parquet", "scenarios.parquet",
                                                     "windows.parquet"))
    return {
        "ingest": ["ingest", str(corpus), "--format", "highd", "--out", str(tracks)] + w,
        "derive": ["derive", str(tracks), "--out", str(derived)] + w,
        "balance": ["balance", str(derived), "--out", str(scen)],
        "window": ["window", str(derived), str(scen), "--out", str(win)] + w,
    }


STAGE_OUT = {"ingest": "tracks.parquet", "derive": "derived.parquet", "balance": "scenarios.parquet",
             "window": "windows.parquet"}

#: the tracks.csv columns ingest reads (highD adapter), for the polars reference
_REF_TRACKS = {"frame": "Int64", "id": "Int64", "x": "Float64", "y": "Float64", "width": "Float64",
               "height": "Float64", "xVelocity": "Float64", "yVelocity": "Float64", "xAcceleration": "Float64",
               "yAcceleration": "Float64", "precedingId": "Int64", "followingId": "Int64",
               "leftPrecedingId": "Int64", "leftAlongsideId": "Int64", "leftFollowingId": "Int64",
               "rightPrecedingId": "Int64", "rightAlongsideId": "Int64", "rightFollowingId": "Int64",
               "laneId": "Int32"}


def polars_reference(corpus: Path, out: Path) -> int:
    """The one-query reader the data path is measured against: every ``*_tracks.csv`` of ``corpus`` scanned
    with ingest's columns and dtypes, joined with its tracksMeta (class, drivingDirection), ingest's column
    mapping (recording id, t_s = frame / frameRate, box corner -> centre, neighbour id 0 -> null), one
    zstd Parquet written (``sink_parquet``). No validation, no derived kinematics: the floor a reader of
    these files cannot go below. Returns the row count."""
    import polars as pl

    parts = []
    for tracks in sorted(corpus.glob("*_tracks.csv")):
        stem = str(tracks)[: -len("_tracks.csv")]
        rate = pl.read_csv(stem + "_recordingMeta.csv", columns=["id", "frameRate"])
        rid, hz = f"{rate['id'][0]:02d}", float(rate["frameRate"][0])
        meta = pl.scan_csv(stem + "_tracksMeta.csv").select("id", "class", "drivingDirection")
        lf = (pl.scan_csv(tracks, schema_overrides={k: getattr(pl, v) for k, v in _REF_TRACKS.items()})
              .select(list(_REF_TRACKS)).join(meta, on="id", how="left", maintain_order="left"))
        nb = [c for c in _REF_TRACKS if c.endswith("Id") and c != "laneId"]
        parts.append(lf.select(
            pl.lit(rid).alias("recording_id"), pl.col("id").alias("track_id"), "frame",
            (pl.col("frame") / hz).alias("t_s"), (pl.col("x") + pl.col("width") / 2).alias("x_m"),
            (pl.col("y") + pl.col("height") / 2).alias("y_m"), "xVelocity", "yVelocity", "xAcceleration",
            "yAcceleration", "width", "height", "class", "laneId", "drivingDirection",
            *[pl.when(pl.col(c) != 0).then(pl.col(c)).alias(c) for c in nb]))
    pl.concat(parts).sink_parquet(out, compression="zstd")
    return pl.scan_parquet(out).select(pl.len()).collect().item()


def compare_data(trees: list[Tree], rounds: int, work: Path, recordings: int, minutes: float, workers: int,
                 stages: list[str], seed: int) -> None:
    sys.path.insert(0, str(BENCH))
    from pipeline_scale import build_corpus

    corpus = build_corpus(work, recordings, minutes, seed)
    ref_out = work / "reference.parquet"
    for rnd in range(rounds):
        order = trees if rnd % 2 == 0 else trees[::-1]
        if rnd % 2:
            _reference(trees[0], corpus, ref_out, work)
        for tree in order:
            wd = work / tree.sha
            wd.mkdir(exist_ok=True)
            cmds = stage_commands(corpus, wd, workers)
            for s in stages:
                (wd / STAGE_OUT[s]).unlink(missing_ok=True)
            for s in stages:
                wall, rss, cpu = _run(tree.cli + cmds[s], tree.env(), wd, wd / f"{s}.log")
                tree.results.setdefault("data", {}).setdefault(s, []).append(
                    {"wall_s": wall, "cpu_s": cpu, "peak_rss_gib": rss})
                print(f"# round {rnd + 1} {s} {tree.label}: {wall:.1f} s wall, {cpu:.1f} s CPU, {rss:.2f} GiB",
                      file=sys.stderr, flush=True)
        if rnd % 2 == 0:
            _reference(trees[0], corpus, ref_out, work)


def _reference(head: Tree, corpus: Path, out: Path, work: Path) -> None:
    out.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--polars-reference", str(corpus), str(out)]
    wall, rss, cpu = _run(cmd, head.env(), work, work / "reference.log")
    head.results.setdefault("reference", []).append({"wall_s": wall, "cpu_s": cpu, "peak_rss_gib": rss})
    print(f"# polars reference: {wall:.1f} s wall, {cpu:.1f} s CPU", file=sys.stderr, flush=True)


def report_data(trees: list[Tree], stages: list[str]) -> None:
    head, bases = trees[0], trees[1:]
    ref = head.results.get("reference", [])
    print("\n## data path (best of the rounds; ratio = HEAD / base, < 1 is faster)\n")
    hdr = ["stage"] + [f"{t.label} wall s" for t in trees] + [f"HEAD / {b.label}" for b in bases] + \
          [f"{t.label} CPU s" for t in trees] + [f"HEAD / {b.label} CPU" for b in bases]
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))

    def best(t: Tree, s: str, k: str) -> float:
        return min(r[k] for r in t.results["data"][s])

    rows = [(s, {t.label: (best(t, s, "wall_s"), best(t, s, "cpu_s")) for t in trees}) for s in stages]
    for combo in (("ingest", "derive"), ("balance", "window")):
        if all(c in stages for c in combo):
            rows.append((" + ".join(combo), {t.label: tuple(sum(best(t, c, k) for c in combo)
                                                          for k in ("wall_s", "cpu_s")) for t in trees}))
    for name, v in rows:
        cells = [name] + [f"{v[t.label][0]:.1f}" for t in trees]
        cells += [f"{v[head.label][0] / v[b.label][0]:.2f}x" for b in bases]
        cells += [f"{v[t.label][1]:.1f}" for t in trees]
        cells += [f"{v[head.label][1] / v[b.label][1]:.2f}x" for b in bases]
        print("| " + " | ".join(cells) + " |")
    peak = {t.label: max(r["peak_rss_gib"] for s in stages for r in t.results["data"][s]) for t in trees}
    print("\npeak RSS GiB: " + ", ".join(f"{k} {v:.2f}" for k, v in peak.items()))
    if ref:
        rw, rc = min(r["wall_s"] for r in ref), min(r["cpu_s"] for r in ref)
        print(f"\npolars one-query reference: {rw:.1f} s wall, {rc:.1f} s CPU (best of {len(ref)})")
        if {"ingest", "derive"} <= set(stages):
            for t in trees:
                w = best(t, "ingest", "wall_s") + best(t, "derive", "wall_s")
                c = best(t, "ingest", "cpu_s") + best(t, "derive", "cpu_s")
                print(f"- {t.label}: ingest + derive = {w / rw:.2f}x the reference's wall time, {c / rc:.2f}x its CPU")


# ---------------------------------------------------------------------------------------------------- main
def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--polars-reference":
        polars_reference(Path(sys.argv[2]), Path(sys.argv[3]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", action="append", required=True, help="a commit to compare with (repeatable)")
    ap.add_argument("--what", default="model,data", help="model, data or both (comma-separated)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (best of them is reported)")
    ap.add_argument("--presets", default="x-track,x-track-ctx")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of each model probe")
    ap.add_argument("--reps", type=int, default=20, help="timed repetitions per model figure and probe")
    ap.add_argument("--workdir", default="/tmp/xtrack-compare", help="corpus, per-tree outputs, scratch")
    ap.add_argument("--cache", default=None, help="exported commits (default: WORKDIR/trees)")
    ap.add_argument("--recordings", type=int, default=60)
    ap.add_argument("--minutes", type=float, default=15)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--json", default=None, help="write every run here")
    args = ap.parse_args()
    what = {w.strip() for w in args.what.split(",") if w.strip()}
    if not what <= {"model", "data"}:
        sys.exit(f"--what: expected model and/or data, got {args.what}")
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    if not set(stages) <= set(STAGES):
        sys.exit(f"--stages: expected a subset of {','.join(STAGES)}")
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else work / "trees"
    trees = [head_tree()] + [export_tree(b, cache) for b in args.base]
    scratch = work / "scratch"
    scratch.mkdir(exist_ok=True)
    print(f"# {' vs '.join(t.label for t in trees)}; {args.rounds} alternating rounds", file=sys.stderr)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    if "model" in what:
        compare_model(trees, presets, args.rounds, args.threads, args.reps, scratch)
    if "data" in what:
        compare_data(trees, args.rounds, work, args.recordings, args.minutes, args.workers, stages, args.seed)
    print(f"# {' vs '.join(t.label for t in trees)}: {args.rounds} alternating rounds, "
          f"model threads {args.threads}" + (f", data workers {args.workers}, {args.recordings} recordings"
                                              if "data" in what else ""))
    if "model" in what:
        report_model(trees, presets)
    if "data" in what:
        report_data(trees, stages)
    if args.json:
        Path(args.json).write_text(json.dumps({t.label: t.results for t in trees}, indent=1))


if __name__ == "__main__":
    main()
