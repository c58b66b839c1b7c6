"""The literature's protocol at dataset scale: ``balance --protocol cslstm`` + ``export-mat`` over a
highD-sized corpus (60 recordings x 15 min, built as ``bench/pipeline_scale.py`` builds it) and over the 53
shared US-101 scenes, each stage as its own process, with a plain polars reference beside it.

Prints one line per figure::

    corpus_rows: N              rows of the tracks table
    samples: N                  samples of the sample set (every split)
    balance_s / balance_cpu_s   wall and CPU seconds (user + system, children included) of `balance --protocol cslstm`
    export_s / export_cpu_s     the same for `export-mat`
    mat_gib                     size of the three .mat files
    balance_peak_rss_gib ...    peak RSS of each stage process and its workers
    reference_s                 a plain polars pass over the same table that computes what the edge filter and the
                                lateral label need (per-track shifts of lane and frame; no grid, no file): the floor
                                a vectorised implementation is held against (ratio printed as protocol_vs_reference)
    writer_s / savemat_s        TestSet.mat's traj + tracks written by xtrack's MatWriter and by scipy.io.savemat
                                (same arrays, alternating, best of 2): the ratio savemat_vs_writer
    us101_s / us101_cpu_s       ingest-free protocol + export over the 53 scenes (from their tracks table)

Usage: python bench/cslstm_scale.py [--workdir /tmp/xtrack-cslstm] [--recordings 60] [--minutes 15]
       [--frame-rate 10] [--us101 ../shared/data/ngsim-us101-commonroad] [--repeat 1]

The machine is shared: wall times depend on the other load; CPU seconds and the ratio to the reference (run
in the same process sequence, alternating, best of ``--repeat``) much less.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pipeline_scale import _run, build_corpus  # noqa: E402

PY = [sys.executable, "-m", "xtrack.cli.main"]


def reference(tracks: Path) -> float:
    """Seconds of a plain polars pass: per track, the 30-frames-back and 40-frames-ahead/back lanes and frames
    (what the edge filter and the lateral label read), counted; in this process."""
    import polars as pl

    t = time.perf_counter()
    lf = pl.scan_parquet(tracks).select("recording_id", "track_id", "frame", "lane_id", "y_m")
    over = ["recording_id", "track_id"]
    q = lf.with_columns(
        (pl.col("frame").shift(30).over(over)).alias("f30"),
        (pl.col("frame").shift(-2).over(over)).alias("f2"),
        pl.col("lane_id").shift(40).over(over).alias("lb"), pl.col("lane_id").shift(-40).over(over).alias("ub"),
        pl.col("y_m").shift(30).over(over).alias("y30"), pl.col("y_m").shift(-50).over(over).alias("y50"),
    ).filter(pl.col("f30").is_not_null() & pl.col("f2").is_not_null()).select(
        pl.len(), ((pl.col("ub") > pl.col("lane_id")) | (pl.col("lane_id") > pl.col("lb"))).sum(),
        (pl.col("y50") - pl.col("y_m")).mean())
    q.collect()
    return time.perf_counter() - t


def writers(mat: Path, repeat: int) -> tuple[float, float]:
    """Best-of-``repeat`` seconds to write ``mat``'s traj + tracks with xtrack's MatWriter and with
    scipy.io.savemat (the same arrays, alternating, in this process)."""
    import numpy as np
    import scipy.io

    from xtrack.pipeline.mat_writer import Cells, MatWriter, iter_blocks

    d = scipy.io.loadmat(mat)
    traj, tracks = d["traj"], d["tracks"]
    cells = {(i, j): np.ascontiguousarray(a.T) for (i, j), a in np.ndenumerate(tracks) if a.size}
    out = mat.parent / "_writer_bench.mat"
    best = [1e9, 1e9]
    for _ in range(repeat):
        t = time.perf_counter()
        with open(out, "wb") as f:
            w = MatWriter(f)
            w.numeric_columns("traj", traj.shape[0], iter_blocks([traj], traj.shape[1]), traj.shape[1])
            w.cells("tracks", Cells(tracks.shape, cells))
        best[0] = min(best[0], time.perf_counter() - t)
        t = time.perf_counter()
        scipy.io.savemat(out, {"traj": traj, "tracks": tracks})
        best[1] = min(best[1], time.perf_counter() - t)
    out.unlink()
    return best[0], best[1]


def stage(cmd: list[str]) -> tuple[float, float, float]:
    return _run(PY + cmd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default="/tmp/xtrack-cslstm")
    ap.add_argument("--recordings", type=int, default=60)
    ap.add_argument("--minutes", type=float, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--us101", default=None, help="folder of the shared US-101 CommonRoad scenes (optional)")
    ap.add_argument("--repeat", type=int, default=1, help="best of N runs of each timed step")
    ap.add_argument("--skip-corpus", action="store_true", help="only the US-101 scenes")
    args = ap.parse_args()
    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    res: dict[str, float] = {}
    if not args.skip_corpus:
        corpus = build_corpus(work, args.recordings, args.minutes, args.seed)
        tracks = work / "tracks.parquet"
        if not tracks.exists():
            stage(["ingest", str(corpus), "--format", "highd", "--out", str(tracks), "--workers", "2"])
        scen, mat = work / "scenarios.parquet", work / "mat"
        best: dict[str, tuple[float, float, float]] = {}
        for _ in range(args.repeat):
            res_ref = reference(tracks)
            res["reference_s"] = min(res.get("reference_s", 1e9), res_ref)
            for name, cmd in (("balance", ["balance", str(tracks), "--protocol", "cslstm", "--out", str(scen),
                                            "--workers", "2"]),
                              ("export", ["export-mat", str(tracks), str(scen), "--out", str(mat), "--workers", "2"])):
                r = stage(cmd)
                if name not in best or r[0] < best[name][0]:
                    best[name] = r
        import pyarrow.parquet as pq

        res["corpus_rows"] = pq.ParquetFile(tracks).metadata.num_rows
        res["samples"] = pq.ParquetFile(scen).metadata.num_rows
        for name, (wall, rss, cpu) in best.items():
            res[f"{name}_s"], res[f"{name}_cpu_s"], res[f"{name}_peak_rss_gib"] = wall, cpu, rss
        res["mat_gib"] = sum(p.stat().st_size for p in mat.glob("*.mat")) / 2**30
        res["protocol_vs_reference"] = (best["balance"][0] + best["export"][0]) / res["reference_s"]
        res["writer_s"], res["savemat_s"] = writers(mat / "TestSet.mat", max(args.repeat, 2))
        res["savemat_vs_writer"] = res["savemat_s"] / res["writer_s"]
    if args.us101:
        d = work / "us101"
        if d.exists():
            shutil.rmtree(d)
        d.mkdir()
        subprocess.run(PY + ["ingest", args.us101, "--format", "commonroad", "--out", str(d / "tracks.parquet"),
                             "--workers", "2"], check=True, capture_output=True)
        wall = cpu = 0.0
        for cmd in (["balance", str(d / "tracks.parquet"), "--protocol", "cslstm", "--out", str(d / "scen.parquet")],
                    ["export-mat", str(d / "tracks.parquet"), str(d / "scen.parquet"), "--out", str(d / "mat")]):
            w, _, c = stage(cmd)
            wall, cpu = wall + w, cpu + c
        res["us101_s"], res["us101_cpu_s"] = wall, cpu
    for k, v in res.items():
        print(f"{k}: {v:.2f}" if isinstance(v, float) else f"{k}: {v}")


if __name__ == "__main__":
    main()
