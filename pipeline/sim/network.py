"""The SUMO road and demand ``xtrack simulate`` writes: nodes/edges (+ ramps), routes, vTypes, FCD filter.

SUMO axes are right-handed (y up). The lower carriageway (highD drivingDirection 2) runs +x with its inner
(left) border on y = 0 and its lanes below it; the upper carriageway (drivingDirection 1) runs -x with its
inner border on y = ``median_m`` and its lanes above it. SUMO lane index 0 is the rightmost lane of travel.

Without ramps or a lane drop each carriageway is one edge (``lower``, ``upper``). Otherwise
(``SimConfig.segmented``) each is, along its direction of travel s (x = s on the lower, x = L - s on the
upper carriageway), the edges that exist of::

    s:  0 .......... aux_start ......... aux_end ........... drop_at ......... L
        <d>_in  (n) | <d>_aux (n + 1)   | <d>_out (n)        | <d>_end (n - drop)
        <d>_on  (1) ^ (parallel ramp      <d>_off (1) (off-ramp, parallel)
        from aux_start - ramp_length)

All edges are straight and parallel: the ramp lanes and the auxiliary lane (lane 0 of ``<d>_aux``) share
one lane band right of the main lanes, so highD's straight lane markings describe them (one more marking
per carriageway). Connections are explicit: main lanes continue straight, the on-ramp feeds aux lane 0,
aux lane 0 continues into the off-ramp or, without one, ends (vehicles on it must merge left: a lane
drop); without an on-ramp nothing feeds aux lane 0, so exiting vehicles reach it by a lane change on
``<d>_aux`` (a deceleration lane). At ``drop_at`` the rightmost ``drop_lanes`` main lanes end (the
downstream bottleneck). Every connection joins lanes of the same band, so no vehicle moves sideways at a
junction: each change of lane band is a lane change.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from xtrack.pipeline.sim.config import (
    CAR_SPEED_FACTOR_BOUNDS,
    RAMP_SPEED_RATIO,
    TRUCK_KEEP_RIGHT_RATIO,
    TRUCK_SPEED_FACTOR_BOUNDS,
    TRUCK_SPEED_FACTOR_DEV,
    TRUCK_SPEED_GAIN_RATIO,
    VTYPES,
    SimConfig,
)
from xtrack.pipeline.sim.tools import SumoTools, run_tool

UPPER_DIR, LOWER_DIR = 1, 2  # highD drivingDirection: 1 upper (-x), 2 lower (+x)
UPPER_EDGE, LOWER_EDGE = "upper", "lower"  # carriageway prefixes of SUMO edge, flow and so vehicle ids
FOV_SHAPE = "observed"  # id of the polygon that restricts the FCD output to the observed section
FOV_MARGIN_M = 20.0


@dataclass(frozen=True)
class Geometry:
    """Lane markings in highD image y (m, downwards), each list sorted top to bottom."""

    upper_markings: tuple[float, ...]
    lower_markings: tuple[float, ...]
    y_offset_m: float  # y_img = -y_sumo + y_offset_m


def lanes_total(cfg: SimConfig) -> int:
    """Lane bands per carriageway: the main lanes plus the auxiliary / ramp band when there are ramps."""
    return cfg.lanes + int(cfg.has_aux)


def geometry(cfg: SimConfig) -> Geometry:
    """Marking positions of the network :func:`build_network` writes (SUMO lanes spread right of the edge line)."""
    n, w = lanes_total(cfg), cfg.lane_width_m
    top_sumo = cfg.median_m + n * w  # outer border of the upper carriageway, SUMO y
    off = cfg.top_margin_m + top_sumo
    upper = tuple(round(off - (top_sumo - k * w), 6) for k in range(n + 1))  # outer -> inner
    lower = tuple(round(off - (-k * w), 6) for k in range(n + 1))  # inner (y_sumo=0) -> outer
    return Geometry(upper, lower, off)


def build_network(cfg: SimConfig, tools: SumoTools, work: Path) -> Path:
    """Write nodes/edges(/connections) XML and run netconvert; returns the ``.net.xml`` path in ``work``."""
    if cfg.segmented:
        nodes, edges, connections = _segmented_network(cfg)
    else:
        (nodes, edges), connections = _straight_network(cfg), None
    (work / "road.nod.xml").write_text(nodes)
    (work / "road.edg.xml").write_text(edges)
    cmd = [str(tools.netconvert), "--node-files", "road.nod.xml", "--edge-files", "road.edg.xml"]
    if connections is not None:
        (work / "road.con.xml").write_text(connections)
        # keep SUMO y = 0 on the lower inner border (netconvert would shift the net to y >= 0)
        cmd += ["--connection-files", "road.con.xml", "--offset.disable-normalization", "true"]
    net = work / "road.net.xml"
    run_tool(cmd + ["--no-turnarounds", "true", "--no-warnings", "true", "-o", net.name], tools, work)
    return net


def _straight_network(cfg: SimConfig) -> tuple[str, str]:
    L, m, n = cfg.road_length_m, cfg.median_m, cfg.lanes
    nodes = (
        "<nodes>\n"
        f'  <node id="lo0" x="0" y="0" type="dead_end"/><node id="lo1" x="{L}" y="0" type="dead_end"/>\n'
        f'  <node id="up0" x="{L}" y="{m}" type="dead_end"/><node id="up1" x="0" y="{m}" type="dead_end"/>\n'
        "</nodes>\n"
    )
    lane = f'numLanes="{n}" speed="{cfg.speed_limit_mps:.4f}" width="{cfg.lane_width_m}"'
    edges = (
        "<edges>\n"
        f'  <edge id="{LOWER_EDGE}" from="lo0" to="lo1" {lane}/>\n'
        f'  <edge id="{UPPER_EDGE}" from="up0" to="up1" {lane}/>\n'
        "</edges>\n"
    )
    return nodes, edges


def _segmented_network(cfg: SimConfig) -> tuple[str, str, str]:
    parts = [_carriageway(cfg, d) for d in (LOWER_EDGE, UPPER_EDGE)]
    nodes, edges, cons = ([line for p in parts for line in p[k]] for k in range(3))
    return (
        "<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n",
        "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
        "<connections>\n" + "\n".join(cons) + "\n</connections>\n",
    )


def main_edges(cfg: SimConfig) -> list[tuple[str, float, float, int]]:
    """The main-road edges of a segmented carriageway in travel order: ``(name, s_from, s_to, lanes)``."""
    n, L = cfg.lanes, cfg.road_length_m
    cuts = [("in", 0.0, n)]
    if cfg.has_aux:
        cuts += [("aux", cfg.aux_start_m, n + 1), ("out", cfg.aux_end_m, n)]
    if cfg.drop_lanes:
        cuts.append(("end", cfg.drop_at_m, n - cfg.drop_lanes))
    return [
        (name, s0, (cuts[i + 1][1] if i + 1 < len(cuts) else L), k) for i, (name, s0, k) in enumerate(cuts)
    ]


def route_edges(cfg: SimConfig, d: str, kind: str = "through") -> str:
    """Edge list of a route on carriageway ``d``: ``through`` the main road, ``exit`` by the off-ramp, or
    ``ramp`` from the on-ramp."""
    if not cfg.segmented:
        return d
    names = [name for name, *_ in main_edges(cfg)]
    if kind == "exit":
        names = names[: names.index("aux") + 1] + ["off"]
    elif kind == "ramp":
        names = ["on"] + names[names.index("aux") :]
    return " ".join(f"{d}_{e}" for e in names)


def _carriageway(cfg: SimConfig, d: str) -> tuple[list[str], list[str], list[str]]:
    """Node, edge and connection lines of carriageway ``d`` (the layout of the module docstring)."""
    L, n, w = cfg.road_length_m, cfg.lanes, cfg.lane_width_m
    lower = d == LOWER_EDGE
    s_ramp = cfg.aux_start_m - cfg.ramp_length_m

    def xy(s: float, lateral: float) -> tuple[float, float]:
        """SUMO x, y of travel coordinate ``s`` and ``lateral`` m right of the inner border."""
        return (s, -lateral) if lower else (L - s, cfg.median_m + lateral)

    def node(nid: str, s: float, lateral: float = 0.0) -> str:
        x, y = xy(s, lateral)
        return f'  <node id="{d}_{nid}" x="{x:g}" y="{y:g}" type="priority"/>'

    def edge(eid: str, a: str, b: str, lanes: int, speed: float, s_shape=None) -> str:
        # ramps get an explicit straight shape on the main road's outer border (their node is the junction's)
        sh = "" if s_shape is None else ' shape="{:g},{:g} {:g},{:g}"'.format(*xy(s_shape[0], n * w),
                                                                          *xy(s_shape[1], n * w))  # fmt: skip
        return (f'  <edge id="{d}_{eid}" from="{d}_{a}" to="{d}_{b}" numLanes="{lanes}" '
                f'speed="{speed:.4f}" width="{w}"{sh}/>')  # fmt: skip

    def con(a: str, b: str, la: int, lb: int) -> str:
        return f'  <connection from="{d}_{a}" to="{d}_{b}" fromLane="{la}" toLane="{lb}"/>'

    v, v_ramp = cfg.speed_limit_mps, cfg.speed_limit_mps * RAMP_SPEED_RATIO
    main = main_edges(cfg)
    nodes = [node(name, s0) for name, s0, _, _ in main] + [node("1", L)]
    node_of = [name for name, *_ in main] + ["1"]
    edges = [edge(name, node_of[i], node_of[i + 1], k, v) for i, (name, _, _, k) in enumerate(main)]
    cons = []
    for (a, _, _, ka), (b, _, _, kb) in zip(main, main[1:]):
        # lane i of a and lane j of b share a band when they count the same from the inner border
        cons += [con(a, b, i, i - ka + kb) for i in range(ka) if 0 <= i - ka + kb < kb]
    if cfg.on_ramp:
        nodes.append(node("R0", s_ramp, n * w))
        edges.append(edge("on", "R0", "aux", 1, v_ramp, (s_ramp, cfg.aux_start_m)))
        cons.append(con("on", "aux", 0, 0))
    if cfg.off_ramp:
        nodes.append(node("R1", L, n * w))
        edges.append(edge("off", "out", "R1", 1, v_ramp, (cfg.aux_end_m, L)))
        cons.append(con("aux", "off", 0, 0))
    return nodes, edges, cons


def _g(v: float) -> str:
    """A vType number as SUMO reads it (6 significant digits: the parsed value is the intended one)."""
    return f"{v:.6g}"


def _lateral(cfg: SimConfig) -> str:
    """vType attributes of the newer settings (SL2015 lateral dynamics, action step) where they differ
    from SUMO's defaults (so a default config writes the vType lines it always wrote)."""
    base = SimConfig()
    out = ""
    if cfg.lc_accel_lat_mps2 != base.lc_accel_lat_mps2:
        out += f' lcAccelLat="{_g(cfg.lc_accel_lat_mps2)}"'
    if cfg.lc_sigma != base.lc_sigma:
        out += f' lcSigma="{_g(cfg.lc_sigma)}"'
    if cfg.action_step_s != base.action_step_s:
        out += f' actionStepLength="{_g(cfg.action_step_s)}"'
    return out


def vtype_xml(cfg: SimConfig) -> str:
    """The ``<vType>`` lines of the demand mix: VTYPES' sizes and speeds with ``cfg``'s driver parameters."""
    out = []
    for t in VTYPES:
        truck = t.highd_class == "Truck"
        share = cfg.truck_share if truck else 1.0 - cfg.truck_share
        dev, (lo, hi) = (
            (TRUCK_SPEED_FACTOR_DEV, TRUCK_SPEED_FACTOR_BOUNDS)
            if truck
            else (cfg.speed_factor_dev, CAR_SPEED_FACTOR_BOUNDS)
        )
        gain = cfg.lc_speed_gain * (TRUCK_SPEED_GAIN_RATIO if truck else 1.0)
        keep = cfg.lc_keep_right * (TRUCK_KEEP_RIGHT_RATIO if truck else 1.0)
        lat = t.max_speed_lat_mps if cfg.max_speed_lat_scale == 1 else _g(t.max_speed_lat_mps * cfg.max_speed_lat_scale)
        out.append(
            f'    <vType id="{t.id}" vClass="{"truck" if truck else "passenger"}" '
            f'probability="{_g(t.share * share)}" length="{t.length_m}" width="{t.width_m}" '
            f'minGap="{_g(cfg.min_gap_m)}" maxSpeed="{t.max_speed_mps}" '
            f'speedFactor="normc({_g(t.speed_factor_mean)},{_g(dev)},{_g(lo)},{_g(hi)})" '
            f'accel="{_g(t.accel_mps2 * cfg.accel_scale)}" decel="{_g(t.decel_mps2 * cfg.decel_scale)}" '
            f'sigma="{_g(cfg.sigma)}" tau="{_g(cfg.tau_s)}" laneChangeModel="SL2015" lcStrategic="1.0" '
            f'lcSpeedGain="{_g(gain)}" lcKeepRight="{_g(keep)}" lcAssertive="{_g(cfg.lc_assertive)}" '
            f'lcCooperative="{_g(cfg.lc_cooperative)}" lcSublane="1.0"{_lateral(cfg)} '
            f'latAlignment="center" maxSpeedLat="{lat}"/>'
        )
    return "\n".join(out)


def _flow(fid: str, route: str, rate_veh_s: float, cfg: SimConfig, depart_lane: str = "random") -> str:
    return (
        f'  <flow id="{fid}" type="mix" route="{route}" begin="0" end="{cfg.end_s:.2f}" '
        f'period="exp({rate_veh_s:.6f})" departLane="{depart_lane}" departSpeed="max" departPosLat="center"/>'
    )


def write_routes(cfg: SimConfig, work: Path) -> Path:
    """vTypeDistribution + Poisson flows (random lane, max safe speed at departure) per carriageway:
    main road through; with ramps also main road -> off-ramp (``exit_share``) and on-ramp -> main road.

    Exiting vehicles depart on the "best" lane for their route (the rightmost main lane): real drivers keep
    right well before an exit, and starting them on a random lane a few hundred metres before it gives
    blocking lane changes that SUMO resolves only by teleporting (measured: gridlock at 830 veh/h/lane
    with 21 % exiting).
    """
    rate = cfg.flow_per_lane_veh_h * cfg.lanes / 3600.0  # main-road vehicles per second per carriageway
    flows = []
    for e in (LOWER_EDGE, UPPER_EDGE):
        through = rate * (1.0 - cfg.exit_share) if cfg.off_ramp else rate
        flows += [f'  <route id="r_{e}" edges="{route_edges(cfg, e)}"/>', _flow(e, f"r_{e}", through, cfg)]
        if cfg.off_ramp and cfg.exit_share > 0:
            flows += [f'  <route id="r_{e}_exit" edges="{route_edges(cfg, e, "exit")}"/>',
                      _flow(f"{e}_exit", f"r_{e}_exit", rate * cfg.exit_share, cfg, "best")]  # fmt: skip
        if cfg.on_ramp and cfg.ramp_flow_veh_h > 0:
            flows += [f'  <route id="r_{e}_ramp" edges="{route_edges(cfg, e, "ramp")}"/>',
                      _flow(f"{e}_ramp", f"r_{e}_ramp", cfg.ramp_flow_veh_h / 3600.0, cfg)]  # fmt: skip
    routes = work / "demand.rou.xml"
    routes.write_text(
        f'<routes>\n  <vTypeDistribution id="mix">\n{vtype_xml(cfg)}\n  </vTypeDistribution>\n'
        + "\n".join(flows)
        + "\n</routes>\n"
    )
    return routes


def write_observed_shape(cfg: SimConfig, work: Path) -> Path:
    """Polygon around the observed section (+ ``FOV_MARGIN_M`` each side) that filters the FCD output.

    SUMO keeps a vehicle when it touches the polygon; the margin exceeds half the longest vehicle, so
    every row whose centre is inside the section is still written (the conversion crops by centre).
    """
    x0, x1 = cfg.observed_start_m - FOV_MARGIN_M, cfg.observed_start_m + cfg.observed_length_m + FOV_MARGIN_M
    width = lanes_total(cfg) * cfg.lane_width_m
    y0, y1 = -width - FOV_MARGIN_M, cfg.median_m + width + FOV_MARGIN_M
    path = work / "observed.add.xml"
    path.write_text(
        f'<additional>\n  <poly id="{FOV_SHAPE}" shape="{x0},{y0} {x1},{y0} {x1},{y1} {x0},{y1} {x0},{y0}" '
        'color="0,0,255" fill="0" layer="0"/>\n</additional>\n'
    )
    return path
