"""Content hashes of input files and of configs (what the stamps and the artifacts' ``inputs`` record)."""

from __future__ import annotations

import hashlib
import json
import mmap
import os
from pathlib import Path


def hash_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Content hash (blake2b, 16 bytes hex) of a file or, for a directory, of all files below it."""
    path = Path(path)
    h = hashlib.blake2b(digest_size=16)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(str(p.relative_to(path) if path.is_dir() else p.name).encode())
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size >= chunk:
                # hash the page cache in place (no copy into Python bytes), one window at a time so the
                # mapped pages never add more than a window to the resident set
                step = _HASH_WINDOW - _HASH_WINDOW % mmap.ALLOCATIONGRANULARITY
                for off in range(0, size, step):
                    with mmap.mmap(f.fileno(), min(step, size - off), access=mmap.ACCESS_READ, offset=off) as m:
                        h.update(m)
            else:
                while b := f.read(chunk):
                    h.update(b)
    return h.hexdigest()


_HASH_WINDOW = 16 << 20  # bytes mapped at a time by hash_file


def hash_json(obj) -> str:
    return hashlib.blake2b(json.dumps(obj, sort_keys=True, default=str).encode(), digest_size=16).hexdigest()
