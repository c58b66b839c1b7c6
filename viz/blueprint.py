"""The default Rerun blueprint of ``xtrack viz``: one tab per target, its scene view following it.

Each target's tab holds a 2D scene view whose origin is ``world/follow/{id}`` (a transform that moves with
the target, logged by ``log.log_follow``), so the view keeps the target in place as time moves while every
other entity is drawn relative to it; beside it the horizon plots and attention weights (as tabs) over the
notes.
A last tab shows the whole road. Only the entity paths of ``viz.entities`` are shared with the loggers.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from xtrack.viz import entities as ent

#: Tabs beyond this many targets would be unreadable; the remaining targets stay reachable in the
#: viewer's entity tree (and in the overview).
MAX_TABS = 12

Bounds = tuple[tuple[float, float], tuple[float, float]]


def _scene_contents(track_ids: list[int], attention_model: str | None) -> list[str]:
    """Everything under /world but the attention, of which only each target's mean (of one model) shows:
    the per-head lines and other models' lines lie on the same neighbour -> target segments and would hide
    each other (they stay in the entity tree, to be switched on in the viewer)."""
    rules = ["+ /world/**", "- /world/attention/**"]
    if attention_model is not None:
        rules += [f"+ /{ent.attention_lines(t, attention_model)}" for t in track_ids]
    return rules


#: share of a plot's width left free right of the horizon, where its legend sits (outside the data)
LEGEND_ROOM = 0.7


def _time_axis(span: tuple[int, int] | None) -> rrb.TimeAxis | None:
    """The x-axis (source frames) of a target's plots: its horizon plus ``LEGEND_ROOM`` of it to the right."""
    if span is None:
        return None
    lo, hi = span
    width = max(hi - lo, 1)
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seq=int(lo - 0.03 * width)),
                                                 end=rrb.TimeRangeBoundary.absolute(seq=int(hi + LEGEND_ROOM * width))),
                        zoom_lock=False)


def build_blueprint(track_ids: list[int], attention_model: str | None = None,
                    follow_bounds: dict[int, Bounds] | None = None,
                    plot_ranges: dict[int, list[tuple[float, float]]] | None = None,
                    horizons: dict[int, tuple[int, int]] | None = None) -> rrb.Blueprint:
    """Tabs ``track {id}`` for the first ``MAX_TABS`` targets, then ``overview``.

    attention_model: the model whose attention the default views show (None: no attention views).
    follow_bounds: per target ((x0, x1), (y0, y1)) in displayed axes relative to the target, the visible
    part of its scene view (``geometry.fit_box``); absent targets get rerun's automatic bounds.
    plot_ranges: per target the y-axis (lo, hi) of each quantity (``ent.QUANTITIES`` order;
    ``kinematics.plot_ranges``). horizons: per target the (first, last) source frame of its plotted
    horizons; the x-axis adds ``LEGEND_ROOM`` of free space on the right, where the legend sits, so it covers
    no data. The plots of a target are tabs of one panel (a_lon, yaw rate, speed, heading, attention), so
    each gets the panel's full height.
    """
    follow_bounds, plot_ranges, horizons = follow_bounds or {}, plot_ranges or {}, horizons or {}
    tabs = []
    for tid in track_ids[:MAX_TABS]:
        x_axis = _time_axis(horizons.get(tid))
        ranges = plot_ranges.get(tid)
        legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=True)
        plots = [rrb.TimeSeriesView(origin=f"/{ent.series_root(tid, q)}", name=label, plot_legend=legend,
                                    axis_x=x_axis,
                                    axis_y=None if ranges is None else rrb.ScalarAxis(range=ranges[i], zoom_lock=False))
                 for i, (q, label) in enumerate(ent.QUANTITIES)]
        if attention_model is not None:
            plots.append(rrb.TimeSeriesView(
                origin=f"/{ent.attention_plot(tid, attention_model)}", name=f"attention ({attention_model})",
                plot_legend=legend, axis_x=x_axis, axis_y=rrb.ScalarAxis(range=(0.0, 1.0), zoom_lock=False)))
        b = follow_bounds.get(tid)
        scene = rrb.Spatial2DView(
            origin=f"/{ent.follow(tid)}", contents=_scene_contents([tid], attention_model),
            name=f"scene (following {tid})",
            visual_bounds=None if b is None else rrb.VisualBounds2D(x_range=b[0], y_range=b[1]))
        # the scene across the whole width (its view is a long strip of road: 3 s of history and 5 s of
        # horizon), the plots and notes side by side below it
        below = rrb.Horizontal(rrb.Tabs(*plots), rrb.TextDocumentView(origin=f"/{ent.note(tid)}", name="notes"),
                               column_shares=[3, 2])
        tabs.append(rrb.Vertical(scene, below, row_shares=[2, 3], name=f"track {tid}"))
    overview = rrb.Spatial2DView(origin="/world", contents=_scene_contents(track_ids, attention_model),
                                 name="overview")
    return rrb.Blueprint(rrb.Tabs(*tabs, overview), collapse_panels=True)
