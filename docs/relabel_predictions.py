"""Copy a predictions file under another model name, so that runs of the same preset trained differently
(e.g. real data only vs pretrained on simulation then fine-tuned) can be scored side by side in one
``xtrack evaluate`` report (one row per name; paired intervals against CV on the same windows).

    python docs/relabel_predictions.py PRED.parquet --prefix sim2real- --out PRED_relabelled.parquet

Every ``model`` value becomes PREFIX + value (``x-track-ctx@seed0`` -> ``sim2real-x-track-ctx@seed0``);
the rows, their order and the file's metadata (windows hash, split, ...) are kept, and the attention
sidecar beside the input, if any, is relabelled beside the output too, through the attention artifact's
writer: its ``predictions`` hash names the relabelled file (a copied hash would mark the sidecar stale:
evaluate would skip its attention, viz refuse it) and its ``model`` the new name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import polars as pl

from xtrack.pipeline import attention as attn
from xtrack.pipeline import io, schema
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.predictions import WHAT, read_predictions_meta, write_predictions


def _relabelled(df: pl.DataFrame, prefix: str) -> pl.DataFrame:
    return df.with_columns((pl.lit(prefix) + pl.col(schema.MODEL)).alias(schema.MODEL))


def relabel(src: Path, prefix: str, out: Path) -> None:
    """Write ``src`` with every model name prefixed by ``prefix`` to ``out`` (and its sidecar beside it)."""
    pairs = [(src, out, WHAT)]
    if attn.sidecar_path(src).is_file():
        pairs.append((attn.sidecar_path(src), attn.sidecar_path(out), "attention artifact"))
    for s, o, what in pairs:  # every output checked before anything is written
        if o.resolve() == s.resolve():
            raise InputError(o, "the output must not be the input")
        io.check_output(o, "relabel", what, inputs=[s])
    write_predictions(_relabelled(pl.read_parquet(src), prefix), out, read_predictions_meta(src))
    if len(pairs) > 1:
        df, meta = attn.read_attention(pairs[1][0])
        attn.write_attention(_relabelled(df, prefix), pairs[1][1], prefix + meta["model"], meta["windows"],
                             io.hash_file(out), meta["layers"], meta["heads"])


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
