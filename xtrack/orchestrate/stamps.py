"""Content-hash stamps that let `xtrack run` skip a stage whose inputs and config are unchanged.

Each artifact ``A`` produced by `run` gets a stamp ``A.stamp.json`` beside it::

    {"stage": "derive", "config": {...}, "inputs": {"tracks": "<blake2b of tracks.parquet>"},
     "output": "<blake2b of A>"}

A stage is skipped only when its stamp exists, the stamp's stage/config/input hashes and the hash of
xtrack's own code (``code``: every ``.py`` file of the pipeline, model, viz and orchestration packages, so an upgrade re-runs
what it may have changed) equal the ones the stage would use now, and the artifact still has the content hash the stamp recorded (so an artifact edited
or replaced by hand is rebuilt). Hashes are of file *contents*, so copying a workdir elsewhere or touching a
file without changing it keeps the cache valid.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.io import atomic_path, hash_file, hash_json, remove_written


def stamp_path(artifact: Path) -> Path:
    artifact = Path(artifact)
    return artifact.with_name(artifact.name + ".stamp.json")


@functools.lru_cache(maxsize=1)
def code_hash() -> str:
    """blake2b of the source of the ``pipeline``, ``model``, ``viz`` and root ``xtrack`` packages (what
    produces the artifacts; the CLI only parses options)."""
    import hashlib

    root = Path(__file__).resolve().parents[2]  # (xtrack/orchestrate/stamps.py: the repository root)
    h = hashlib.blake2b(digest_size=16)
    for pkg in ("pipeline", "model", "viz", "xtrack"):
        for p in sorted((root / pkg).rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def make_stamp(stage: str, config: dict, inputs: dict[str, Path]) -> dict:
    """The stamp of a stage about to run. An input that does not exist hashes as ``None``: optional inputs
    (an attention sidecar that a model without attention never writes) then still decide freshness, and a
    required one makes the stage itself fail with its own error."""
    return {
        "stage": stage,
        "code": code_hash(),
        "config": json.loads(json.dumps(config, sort_keys=True, default=str)),
        "inputs": {k: hash_file(p) if Path(p).exists() else None for k, p in sorted(inputs.items())},
    }


def is_fresh(artifact: Path, stamp: dict) -> bool:
    """True when ``artifact`` exists and was produced from exactly ``stamp``'s stage, config and inputs."""
    artifact = Path(artifact)
    sp = stamp_path(artifact)
    if not artifact.exists() or not sp.exists():
        return False
    try:
        old = json.loads(sp.read_text())
    except (OSError, ValueError):
        return False
    keys = ("stage", "code", "config", "inputs")
    want = {k: stamp[k] for k in keys}
    have = {k: old.get(k) for k in keys}
    return hash_json(want) == hash_json(have) and old.get("output") == hash_file(artifact)


def write_stamp(artifact: Path, stamp: dict) -> None:
    data = dict(stamp, output=hash_file(artifact))
    with atomic_path(stamp_path(artifact)) as tmp:
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))


def check(artifact: Path) -> None:
    """InputError unless the stamp path of ``artifact`` is absent or a stamp file (JSON with a stage)."""
    sp = stamp_path(artifact)
    if not os.path.lexists(sp):
        return
    try:
        ok = sp.is_file() and not sp.is_symlink() and "stage" in json.loads(sp.read_text())
    except (OSError, ValueError, TypeError):
        ok = False
    if not ok:
        raise InputError(sp, "exists and is not an xtrack stamp; refusing to replace it")


def remove(artifact: Path) -> None:
    """Delete an artifact xtrack wrote (``io.remove_written``: of a directory only its own files) and its
    stamp. Callers check the artifact first (``io.check_output``)."""
    remove_written(artifact)
    stamp_path(artifact).unlink(missing_ok=True)
