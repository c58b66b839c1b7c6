"""Make this folder's fixture with the code of d9c6c66 on PYTHONPATH (README.md): train preset
x-track-slstm-lstm for one epoch on the synthetic recording of tests/test_train_predict_evaluate.py, export
its weights, record its predictions and the shipped model's on ``synthetic_batch(40, seed=23)``."""

from __future__ import annotations

import sys
from pathlib import Path


def main(out: Path) -> None:
    import torch

    import xtrack

    sys.path.insert(0, str(Path(xtrack.__file__).resolve().parents[1] / "tests"))
    from test_train_predict_evaluate import REC, _tracks

    from xtrack.model.xnet import synthetic_batch
    from xtrack.pipeline import io
    from xtrack.pipeline.balance import BalanceConfig, balance
    from xtrack.pipeline.checkpoint import export_weights, load_model
    from xtrack.pipeline.derive import derive
    from xtrack.pipeline.schema import RecordingMeta
    from xtrack.pipeline.train import train
    from xtrack.pipeline.train_config import TrainConfig
    from xtrack.pipeline.window import window

    d = out / "work"
    d.mkdir(parents=True)
    recs = {REC: RecordingMeta(REC, 10.0, True, "synthetic").to_json()}
    io.write_parquet(_tracks(), d / "tracks.parquet", {"stage": "ingest", "config": {}, "recordings": recs,
                                                       "inputs": {}})
    derive(d / "tracks.parquet", d / "derived.parquet")
    balance(d / "derived.parquet", d / "scenarios.parquet",
            BalanceConfig(segment_s=10.0, stride_s=0.4, balance=False, split=(5.0, 2.0, 1.0)))
    window(d / "derived.parquet", d / "scenarios.parquet", d / "windows.parquet")
    train(d / "windows.parquet", d / "run", TrainConfig(model="x-track-slstm-lstm", epochs=1, device="cpu"),
          progress=False)
    ckpt = out / "x-track-slstm-lstm_d9c6c66.pt"
    export_weights(d / "run", ckpt)
    batch = synthetic_batch(40, seed=23)
    model, shipped = load_model(ckpt).eval(), load_model("pretrained").eval()
    with torch.inference_mode():
        o, o1 = model(batch), model(batch.index(slice(0, 1)))
        rec = {"xy": o.xy.clone(), "controls": o.controls.clone(), "xy1": o1.xy.clone(),
               "pretrained_xy": shipped(batch).xy.clone(),
               "capability": torch.backends.cpu.get_cpu_capability(), "torch": str(torch.__version__)}
    torch.save(rec, out / "predictions_d9c6c66.pt")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
