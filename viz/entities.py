"""Entity paths and series names of an ``xtrack viz`` recording: the contract between the loggers
(``viz.log``) and the default layout (``viz.blueprint``), so neither imports the other.

Entity layout (positions in the recording's **source** frame, metres)::

    world/road                                          static LineStrips2D, the recording's lane polylines
    world/vehicles/{track_id}                           oriented box outline over time (+ static label, colour)
    world/vehicles/{track_id}/trail                     last ``trail_steps`` centres
    world/predictions/{track_id}/{model}                predicted future from t0 (t0 centre + T_f points;
                                                        a multi-modal model's most likely mode)
    world/predictions/{track_id}/{model}/mode{k}        its other modes, k = 1..K-1 (less likely as k grows)
    world/predictions/{track_id}/ground_truth           true future from t0
    world/attention/{track_id}/{model}/mean             neighbour -> target lines, width/colour = weight
                                                        (mean over the heads of the last layer)
    world/attention/{track_id}/{model}/layer{l}/head{h} the same per layer (1-based, as in the artifact) and head
    world/follow/{track_id}                             Transform3D: the target's position (display axes) over time
    plots/{track_id}/{a_lon|yaw_rate|speed|heading}/{model|ground_truth}   horizon time series
    plots/{track_id}/{quantity}/{model}/beyond          its points beyond the plot's y-range (drawn on the edge)
    plots/{track_id}/attention/{model}/mean             the S slot weights at t0 (Scalars, one series per slot)
    plots/{track_id}/attention/{model}/layer{l}/head{h}
    notes/{track_id}                                    markdown: maneuver, per-model ADE/FDE

Timelines: ``frame`` (source frame, sequence) and ``time`` (seconds since recording start, duration).
"""

from __future__ import annotations

import re

from xtrack.pipeline import schema

GROUND_TRUTH = "ground_truth"
#: (entity name, axis label) of the four horizon time series, in plot order
QUANTITIES: tuple[tuple[str, str], ...] = (
    ("a_lon", "a_lon [m/s²]"),
    ("yaw_rate", "yaw rate [rad/s]"),
    ("speed", "speed [m/s]"),
    ("heading", "heading [rad, local]"),
)
SLOT_NAMES: tuple[str, ...] = ("self",) + tuple(c.removesuffix("_id") for c in schema.NEIGHBOUR_COLUMNS)
MEAN = "mean"
#: child of a horizon series: the points beyond its plot's y-range, marked (``log.log_rollouts``)
BEYOND = "beyond"
#: world subtrees drawn in source coordinates (mirrored together for y-up sources, see ``log.log_frame``)
WORLD_ROOTS: tuple[str, ...] = ("world/road", "world/vehicles", "world/predictions", "world/attention")
ROAD = "world/road"


def entity_name(name: str) -> str:
    """A model/run name made safe as one entity-path part (no '/', spaces or quotes)."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", name) or "_"


def vehicle(tid: int) -> str:
    return f"world/vehicles/{tid}"


def prediction(tid: int, name: str) -> str:
    return f"world/predictions/{tid}/{entity_name(name)}"


def prediction_mode(tid: int, name: str, mode: int) -> str:
    """Mode ``mode`` (>= 1) of a multi-modal model's prediction; mode 0 is :func:`prediction` itself."""
    return f"{prediction(tid, name)}/mode{mode}"


def head_name(layer: int, head: int) -> str:
    """``layer{l}/head{h}``: layer 1-based, head 0-based, as in the attention artifact."""
    return f"layer{layer}/head{head}"


def attention_lines(tid: int, model: str, part: str = MEAN) -> str:
    return f"world/attention/{tid}/{entity_name(model)}/{part}"


def attention_plot(tid: int, model: str, part: str = MEAN) -> str:
    return f"plots/{tid}/attention/{entity_name(model)}/{part}"


def follow(tid: int) -> str:
    return f"world/follow/{tid}"


def series_root(tid: int, quantity: str) -> str:
    return f"plots/{tid}/{quantity}"


def series(tid: int, quantity: str, name: str) -> str:
    return f"{series_root(tid, quantity)}/{entity_name(name)}"


def note(tid: int) -> str:
    return f"notes/{tid}"
