"""Simulation throughput: simulated minutes of traffic per wall-clock minute of ``xtrack simulate --hours``.

Runs the corpus build command as users run it (a fresh output folder each time)::

    xtrack simulate --hours H --minutes M --workers N --seed S --frame-rate R --out WORKDIR/run<i>

``--repeats`` times and prints, one per line::

    run_<i>_wall_s: N
    run_<i>_sim_min_per_wall_min: N
    run_<i>_cpu_s: N                  (user + system CPU seconds of the command and its children)
    run_<i>_sim_min_per_cpu_min: N    (on a shared machine the wall figure depends on the other load, this
                                       much less; N idle cores give about N times it)
    recordings: N
    simulated_min: N
    best_sim_min_per_wall_min: N      (the best run: the least disturbed by other load)
    hours_in_30_min_at_best: N        (the target is >= 5 h in <= 30 min on 2 cores)

Usage: python bench/sim_throughput.py [--hours 5] [--minutes 15] [--workers 2] [--seed 0]
       [--frame-rate 10] [--repeats 1] [--workdir /tmp/xtrack-simbench]

The same seeds give the same recordings every run, so runs differ only by machine load. Output folders are
removed after each run unless ``--keep``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, default=5.0)
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frame-rate", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workdir", default="/tmp/xtrack-simbench")
    ap.add_argument("--keep", action="store_true", help="keep the simulated recordings")
    a = ap.parse_args()

    from xtrack.pipeline.sim.corpus import CorpusConfig

    corpus = CorpusConfig(hours=a.hours, minutes=a.minutes, seed=a.seed, workers=a.workers,
                          frame_rate_hz=a.frame_rate)  # fmt: skip
    corpus.validate()
    sim_min = corpus.recordings * corpus.minutes
    work = Path(a.workdir)
    rates = []
    for i in range(a.repeats):
        out = work / f"run{i}"
        if out.exists():
            shutil.rmtree(out)
        cmd = [sys.executable, "-m", "xtrack.cli.main", "simulate", "--hours", str(a.hours), "--minutes",
               str(a.minutes), "--workers", str(a.workers), "--seed", str(a.seed), "--frame-rate",
               str(a.frame_rate), "--out", str(out)]  # fmt: skip
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        _, status, ru = os.wait4(proc.pid, 0)  # rusage of the command and the children it waited for
        wall = time.perf_counter() - t
        if os.waitstatus_to_exitcode(status) != 0:
            sys.exit(f"simulate failed: {' '.join(cmd)}")
        cpu = ru.ru_utime + ru.ru_stime
        rates.append(sim_min / (wall / 60))
        print(f"run_{i}_wall_s: {wall:.1f}", flush=True)
        print(f"run_{i}_sim_min_per_wall_min: {rates[-1]:.1f}", flush=True)
        print(f"run_{i}_cpu_s: {cpu:.1f}", flush=True)
        print(f"run_{i}_sim_min_per_cpu_min: {sim_min / (cpu / 60):.1f}", flush=True)
        if not a.keep:
            shutil.rmtree(out)
    print(f"recordings: {corpus.recordings}")
    print(f"simulated_min: {sim_min:g}")
    print(f"best_sim_min_per_wall_min: {max(rates):.1f}")
    print(f"hours_in_30_min_at_best: {max(rates) * 30 / 60:.2f}")


if __name__ == "__main__":
    main()
