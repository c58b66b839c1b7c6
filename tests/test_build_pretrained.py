"""bench/build_pretrained.sh, the one script that rebuilds the shipped model: on a short corpus it gives the
same weights twice, and rerunning it on a finished build resumes (and changes) nothing."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch
from test_simulate import needs_sumo

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "build_pretrained.sh"


def _run(workdir: Path, stage: str, epochs: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, EPOCHS=str(epochs), WORKERS="1",
               TRAIN_ARGS="--batch-size 32 --min-epoch-steps 0 --device cpu",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    return subprocess.run(["bash", str(SCRIPT), str(workdir), stage], env=env, capture_output=True, text=True)


def _weights(run: Path) -> dict:
    return torch.load(run / "best.pt", map_location="cpu", weights_only=True)["state_dict"]


@needs_sumo
def test_rebuild_script_gives_the_same_weights_twice_and_resumes(tmp_path):
    # a short corpus: one 2.5-minute recording of the default road (the script's own simulate stage is
    # `xtrack simulate --hours`, whose recordings rebuild byte for byte: tests/test_sim_corpus.py)
    corpus = tmp_path / "a" / "corpus"
    r = subprocess.run([str(Path(sys.executable).parent / "xtrack"), "simulate", "--minutes", "2.5", "--seed", "3",
                        "--frame-rate", "10", "--out", str(corpus)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    shutil.copytree(corpus, tmp_path / "b" / "corpus")
    for w in ("a", "b"):
        r = _run(tmp_path / w, "ingest", epochs=2)
        assert r.returncode == 0, r.stderr
    a, b = _weights(tmp_path / "a" / "run"), _weights(tmp_path / "b" / "run")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # rerunning the train stage of a finished run resumes it (--resume: nothing left to do), weights unchanged
    before = (tmp_path / "a" / "run" / "best.pt").read_bytes()
    r = _run(tmp_path / "a", "train", epochs=2)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a" / "run" / "best.pt").read_bytes() == before
    bad = _run(tmp_path / "c", "bogus", epochs=1)
    assert bad.returncode == 2 and "FROM_STAGE" in bad.stderr
