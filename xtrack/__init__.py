"""xtrack: physics-aware highway trajectory prediction (X-TRACK / X-TRAJ), as a library.

Every stage of the CLI is a function over files, with its frozen config dataclass::

    from xtrack import ingest, derive, balance, window, train, predict, evaluate
    from xtrack import BalanceConfig, TrainConfig, PredictConfig

    ingest(["data/highd"], "highd", "work/tracks.parquet")
    derive("work/tracks.parquet", "work/derived.parquet")
    balance("work/derived.parquet", "work/scenarios.parquet", BalanceConfig(seed=0))
    window("work/derived.parquet", "work/scenarios.parquet", "work/windows.parquet")
    train("work/windows.parquet", "work/runs/ctx", TrainConfig(model="x-track-ctx"))
    predict("work/windows.parquet", "work/pred.parquet", PredictConfig(source="work/runs/ctx"))
    report, markdown = evaluate(["work/pred.parquet"], "work/windows.parquet", "work/report")

and artifacts are read back with ``read_parquet`` (any xtrack Parquet + its metadata), ``load_windows``
(windows.parquet -> ``WindowBatch`` tensors + index), ``read_attention`` and ``load_model`` (a run
directory, checkpoint or "pretrained" -> the ``torch.nn.Module``). Names are imported on first use, so
``import xtrack`` stays light (and ``xtrack.model`` never pulls in polars).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> module that defines it
_API: dict[str, str] = {
    "ingest": "xtrack.pipeline.ingest",
    "derive": "xtrack.pipeline.derive", "DeriveConfig": "xtrack.pipeline.derive",
    "balance": "xtrack.pipeline.balance", "BalanceConfig": "xtrack.pipeline.balance",
    "window": "xtrack.pipeline.window", "WindowConfig": "xtrack.pipeline.window",
    "train": "xtrack.pipeline.train", "TrainConfig": "xtrack.pipeline.train_config",
    "predict": "xtrack.pipeline.predict", "PredictConfig": "xtrack.pipeline.predict_config",
    "evaluate": "xtrack.pipeline.evaluate",
    "simulate": "xtrack.pipeline.sim", "SimConfig": "xtrack.pipeline.sim",
    "simulate_corpus": "xtrack.pipeline.sim.corpus", "CorpusConfig": "xtrack.pipeline.sim.corpus",
    "run": "xtrack.orchestrate.run", "RunConfig": "xtrack.orchestrate.run",
    "crossval": "xtrack.orchestrate.crossval", "CrossvalConfig": "xtrack.orchestrate.crossval",
    "read_parquet": "xtrack.pipeline.io", "read_meta": "xtrack.pipeline.io",
    "load_windows": "xtrack.pipeline.windows",
    "read_attention": "xtrack.pipeline.attention",
    "load_model": "xtrack.pipeline.checkpoint",
    "InputError": "xtrack.pipeline.errors",
    "WindowBatch": "xtrack.model.batch",
}
__all__ = sorted(_API)


def __getattr__(name: str):
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value  # cache: later lookups do not come back here
        return value
    raise AttributeError(f"module 'xtrack' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
