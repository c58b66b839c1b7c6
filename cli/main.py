"""Console entry point: ``xtrack = cli.main:app``. Importing the command modules registers their commands."""

from __future__ import annotations

from xtrack.cli import (  # noqa: F401  (imported for their @app.command side effects)
    ingest_cmd,
    mat_cmd,
    mcap_cmd,
    model_cmd,
    run_cmd,
    sim_cmd,
    stages_cmd,
    viz_cmd,
)
from xtrack.cli.app import app

__all__ = ["app"]

if __name__ == "__main__":
    app()
