"""The stage executor behind `xtrack run`, `demo` and `crossval`: run stages in order, skip fresh ones.

Each artifact has a content-hash stamp (``orchestrate.stamps``); a stage whose stamp matches is skipped and says
so. When a stage fails, every artifact *after* it is deleted (it would be stale) and the ones before it are
left as they are, so the next run resumes at the failed stage.

Before anything runs or is removed, every stage's ``check`` (its config's ``validate`` and
``io.check_output`` of its artifact) is called: a bad option or an output path holding something xtrack
did not write stops the whole run with nothing touched. Removing an artifact removes only what xtrack wrote
(``io.remove_written``: of a directory, the files its manifest lists).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from xtrack.orchestrate import stamps
from xtrack.pipeline.errors import InputError


@dataclass
class Stage:
    """One stage: its artifact ``output``, the ``inputs`` whose content it depends on, the ``config`` that
    is stamped (a JSON-able dict) and ``fn`` that writes ``output``."""

    name: str
    output: Path
    inputs: dict[str, Path]
    config: dict
    fn: Callable[[], object]
    is_dir: bool = False
    #: raises InputError when the stage cannot run (bad config, unacceptable output path); runs before
    #: any stage does
    check: Callable[[], object] | None = None


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def execute(stages: list[Stage]) -> dict[str, str]:
    """Run ``stages`` in order, skipping fresh ones. Returns {stage name: "skipped" | "ran"}."""
    status: dict[str, str] = {}
    for st in stages:
        if st.check is not None:
            st.check()
        stamps.check(st.output)
    for i, st in enumerate(stages):
        stamp = stamps.make_stamp(st.name, st.config, st.inputs)
        if stamps.is_fresh(st.output, stamp):
            _log(f"[skip] {st.name}: inputs and config unchanged ({st.output})")
            status[st.name] = "skipped"
            continue
        _log(f"[run ] {st.name} -> {st.output}")
        t = time.perf_counter()
        try:
            # The stale artifact must not survive a failed rebuild (nor its stamp).
            stamps.remove(st.output)
            st.fn()
            if not st.output.exists():
                raise InputError(st.output, f"stage {st.name} finished without writing its artifact")
        except BaseException:
            for later in stages[i:]:
                stamps.remove(later.output)
            raise
        stamps.write_stamp(st.output, stamp)
        status[st.name] = "ran"
        _log(f"[done] {st.name} in {time.perf_counter() - t:.1f} s")
    return status
