"""Copy a predictions file under another model name, so that runs of the same preset trained differently
(e.g. real data only vs pretrained on simulation then fine-tuned) can be scored side by side in one
``xtrack evaluate`` report (one row per name; paired intervals against CV on the same windows).

    python docs/relabel_predictions.py PRED.parquet --prefix sim2real- --out PRED_relabelled.parquet

Every ``model`` value becomes PREFIX + value (``x-track-ctx@seed0`` -> ``sim2real-x-track-ctx@seed0``);
the rows, their order and the file's metadata (windows hash, split, ...) are kept, and the attention
sidecar beside the input, if any, is relabelled beside the output too.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import polars as pl

from xtrack.pipeline import io, schema
from xtrack.pipeline.attention import sidecar_path
from xtrack.pipeline.errors import InputError


def relabel(src: Path, prefix: str, out: Path) -> None:
    for s, o in ((src, out), (sidecar_path(src), sidecar_path(out))):
        if s == src or s.is_file():
            if o.resolve() == s.resolve():
                raise InputError(o, "the output must not be the input")
            io.check_output(o, "relabel", "predictions file", inputs=[s])
            df = pl.read_parquet(s).with_columns((pl.lit(prefix) + pl.col(schema.MODEL)).alias(schema.MODEL))
            io.write_parquet(df, o, io.read_meta(s))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pred", type=Path)
    ap.add_argument("--prefix", required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    try:
        relabel(a.pred, a.prefix, a.out)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
