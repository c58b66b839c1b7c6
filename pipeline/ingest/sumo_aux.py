"""The SUMO adapter's side inputs (``ingest.sumo``): vehicle types (a vtypes JSON or a SUMO XML with
``<vType>``) for the vehicles' sizes and classes, and the road network (``.net.xml``) for lane directions and
the polylines drawn."""

from __future__ import annotations

import json
import math
from pathlib import Path

from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest.validate import check_file, parse_xml
from xtrack.pipeline.schema import VEHICLE_CLASSES

#: (class, length m, width m) by vType id prefix, first match wins; the last entry is the default
PREFIX_DEFAULTS: tuple[tuple[tuple[str, ...], str, float, float], ...] = (
    (("truck", "trailer"), "truck", 12.0, 2.5),
    (("bus", "coach"), "other", 12.0, 2.5),
    (("moto",), "motorcycle", 2.2, 0.9),
    ((), "car", 5.0, 1.8),
)
#: SUMO vClass -> schema vehicle class
VCLASS_MAP = {
    "passenger": "car", "private": "car", "taxi": "car", "evehicle": "car", "delivery": "car",
    "truck": "truck", "trailer": "truck", "motorcycle": "motorcycle", "moped": "motorcycle",
}  # fmt: skip


def load_vtypes(path: Path | None) -> dict[str, tuple[str, float, float]]:
    """``{type id: (class, length m, width m)}`` from a JSON map or a SUMO XML with ``<vType>``."""
    if path is None:
        return {}
    path = check_file(path)
    if path.suffix.lower() == ".json":
        try:
            raw = json.loads(path.read_text())
            out = {}
            for k, v in raw.items():
                cls = str(v.get("class", type_defaults(k)[0])).lower()
                out[str(k)] = (
                    cls if cls in VEHICLE_CLASSES else "other",
                    float(v["length"]),
                    float(v["width"]),
                )
            return _finite_sizes(out, path)
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise InputError(
                path, f"not a vtypes JSON {{type: {{length, width, class}}}}: {type(e).__name__} {e}"
            ) from None
    root = parse_xml(path, "SUMO vType file")
    out = {}
    for vt in root.iter("vType"):
        tid = vt.get("id")
        if tid is None:
            continue
        d_cls, d_len, d_wid = type_defaults(tid)
        vclass = vt.get("vClass")
        cls = VCLASS_MAP.get(vclass, "other") if vclass else d_cls
        try:
            out[tid] = (cls, float(vt.get("length", d_len)), float(vt.get("width", d_wid)))
        except ValueError:
            raise InputError(path, f"vType '{tid}' has a non-numeric length or width") from None
    if not out:
        raise InputError(path, "no <vType> elements found")
    return _finite_sizes(out, path)


def _finite_sizes(types: dict[str, tuple[str, float, float]], path: Path) -> dict[str, tuple[str, float, float]]:
    bad = next((t for t, (_, n, w) in types.items() if not (0 < n < math.inf and 0 < w < math.inf)), None)
    if bad is not None:
        raise InputError(path, f"vType '{bad}': length and width must be finite and > 0, got "
                               f"{types[bad][1]} x {types[bad][2]}")
    return types


def type_defaults(type_id: str) -> tuple[str, float, float]:
    """(class, length m, width m) of a vType id no vtypes file lists: :data:`PREFIX_DEFAULTS` by its prefix."""
    low = type_id.lower()
    for prefixes, cls, length, width in PREFIX_DEFAULTS:
        if not prefixes or low.startswith(prefixes):
            return cls, length, width
    raise AssertionError("unreachable: the last default has no prefix")


def load_net(path: Path | None) -> tuple[dict[str, float], list[list[list[float]]]]:
    """``({lane id: direction rad}, polylines of the non-internal lanes)`` from a ``.net.xml``."""
    if path is None:
        return {}, []
    root = parse_xml(path, "SUMO net file")
    dirs: dict[str, float] = {}
    lines: list[list[list[float]]] = []
    for edge in root.iter("edge"):
        internal = edge.get("function") == "internal"
        for lane in edge.iter("lane"):
            try:
                pts = [[float(v) for v in p.split(",")[:2]] for p in lane.get("shape", "").split()]
            except ValueError:
                raise InputError(path, f"lane '{lane.get('id')}' has an unreadable shape") from None
            if len(pts) < 2:
                continue
            dirs[lane.get("id")] = math.atan2(pts[-1][1] - pts[0][1], pts[-1][0] - pts[0][0])
            if not internal:
                lines.append(pts)
    if not dirs:
        raise InputError(path, "not a SUMO net: no lanes with a shape")
    return dirs, lines
