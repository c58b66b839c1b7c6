"""Shared fixtures. Real data lives in ../shared/data and is optional: tests that need it skip without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
US101_DIR = Path(os.environ.get("XTRACK_US101_DIR", REPO.parent / "shared" / "data" / "ngsim-us101-commonroad"))

# Keep torch to the machine's cores and make CLI error panels wide enough to assert on.
os.environ.setdefault("COLUMNS", "300")


@pytest.fixture(scope="session")
def us101_dir() -> Path:
    if not US101_DIR.is_dir() or not any(US101_DIR.glob("*.xml")):
        pytest.skip(f"real US-101 CommonRoad data not found at {US101_DIR}")
    return US101_DIR


@pytest.fixture(scope="session")
def us101_windows(us101_dir, tmp_path_factory) -> Path:
    """Real windows, read-only for the tests: the US-101 scenes of maps 22 and 1 through ingest, derive,
    balance (every candidate, split by map / time segment) and window."""
    from xtrack.pipeline.balance import BalanceConfig, balance
    from xtrack.pipeline.derive import derive
    from xtrack.pipeline.ingest import ingest
    from xtrack.pipeline.window import window

    d = tmp_path_factory.mktemp("us101_windows")
    files = sorted(us101_dir.glob("USA_US101-22_1*.xml")) + sorted(us101_dir.glob("USA_US101-1_1*.xml"))
    ingest(files, "commonroad", d / "tracks.parquet")
    derive(d / "tracks.parquet", d / "derived.parquet")
    balance(d / "derived.parquet", d / "scen.parquet", BalanceConfig(balance=False, split=(1.0, 1.0, 1.0)))
    window(d / "derived.parquet", d / "scen.parquet", d / "windows.parquet")
    return d / "windows.parquet"


@pytest.fixture(scope="session")
def stage_artifacts(tmp_path_factory) -> dict[str, Path]:
    """One artifact of every stage, read-only for the tests: ``tracks``, ``derived``, ``scenarios``,
    ``windows`` (the synthetic recording of test_train_predict_evaluate: 25 / 10 / 5 windows), ``run`` (one
    epoch of its model), ``pred`` (the run on all windows, with attention), ``cv`` (CV on the test split)."""
    from test_train_predict_evaluate import MODEL, REC, _tracks

    from xtrack.pipeline import io
    from xtrack.pipeline.balance import BalanceConfig, balance
    from xtrack.pipeline.derive import derive
    from xtrack.pipeline.predict import predict
    from xtrack.pipeline.predict_config import PredictConfig
    from xtrack.pipeline.schema import RecordingMeta
    from xtrack.pipeline.train import train
    from xtrack.pipeline.train_config import TrainConfig
    from xtrack.pipeline.window import window

    d = tmp_path_factory.mktemp("stage_artifacts")
    recs = {REC: RecordingMeta(REC, 10.0, True, "synthetic").to_json()}
    io.write_parquet(_tracks(), d / "tracks.parquet", {"stage": "ingest", "config": {}, "recordings": recs,
                                                       "inputs": {}})
    derive(d / "tracks.parquet", d / "derived.parquet")
    balance(d / "derived.parquet", d / "scenarios.parquet",
            BalanceConfig(segment_s=10.0, stride_s=0.4, balance=False, split=(5.0, 2.0, 1.0)))
    window(d / "derived.parquet", d / "scenarios.parquet", d / "windows.parquet")
    train(d / "windows.parquet", d / "run", TrainConfig(model=MODEL, epochs=1, device="cpu"), progress=False)
    predict(d / "windows.parquet", d / "pred.parquet", PredictConfig(source=str(d / "run"), split="all"))
    predict(d / "windows.parquet", d / "cv.parquet", PredictConfig(source="cv"))
    names = ("tracks", "derived", "scenarios", "windows", "pred", "cv")
    return {n: d / f"{n}.parquet" for n in names} | {"run": d / "run", "dir": d}


@pytest.fixture(scope="module")
def one_thread():
    """The CI box is small and shared: one intra-op thread is several times faster than two there for
    these small models. Use with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
