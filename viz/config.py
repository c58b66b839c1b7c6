"""``xtrack viz``'s config (kept apart from ``viz.scene`` so the CLI reads its help and defaults without
importing torch)."""

from __future__ import annotations

from dataclasses import dataclass

from xtrack.model.config_fields import setting


@dataclass(frozen=True)
class VizConfig:
    """Options of ``xtrack viz``. Sizes in metres; ``trail_steps`` in samples of the windows' rate.
    ``sidecars``: also read the attention artifact beside each predictions file when there is one.
    ``scenarios`` windows are shown, at most ``per_vehicle`` of each vehicle, taken in turn from each
    maneuver class (:func:`viz.scene.spread_rows`), so the first dozen span vehicles and maneuvers."""

    # help and bounds are the command line's too (``cli.options``)
    scenarios: int = setting(12, "number of windows to show, spread over vehicles and maneuver classes", lo=1)
    per_vehicle: int = setting(1, "windows of one vehicle at most", lo=1)
    recording: str | None = setting(None, "recording id to show", unset="the first recording with predictions")
    default_length_m: float = 4.5
    default_width_m: float = 1.8
    trail_steps: int = 16
    application_id: str = "xtrack"
    sidecars: bool = True
