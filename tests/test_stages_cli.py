"""CLI: derive -> balance -> window through `xtrack`, bad input -> one line, exit 2, nothing at --out."""

from __future__ import annotations

import numpy as np
import polars as pl
from test_balance import lane_change_track
from test_derive import rec, write_tracks
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline import io, schema
from xtrack.pipeline.windows import load_windows

RUNNER = CliRunner(env={"COLUMNS": "300"})


def tracks(tmp_path):
    parts = [lane_change_track("r", 1, 200, True), lane_change_track("r", 2, 260, False, frame0=20),
             lane_change_track("r", 3, 900, True, frame0=40)]
    return write_tracks(tmp_path / "tracks.parquet", parts, [rec("r", 25.0, True)])


def invoke(*args):
    return RUNNER.invoke(app, [str(a) for a in args])


def test_chain_derive_balance_window(tmp_path):
    t = tracks(tmp_path)
    d, s, w = tmp_path / "derived.parquet", tmp_path / "scen.parquet", tmp_path / "win.parquet"
    r = invoke("derive", t, "--out", d, "--window-s", "0.6", "--polyorder", "3")
    assert r.exit_code == 0, r.output
    assert "derive:" in r.stderr
    assert io.read_meta(d)["config"]["polyorder"] == 3
    r = invoke("balance", d, "--out", s, "--split", "1:0:0", "--seed", "4", "--workers", "2")
    assert r.exit_code == 0, r.output
    sc, meta = io.read_parquet(s)
    # every class present in train -> equal counts (25 lane-change anchors each, 3 tracks)
    assert meta["counts"]["train"] == {schema.KEEP_LANE: 25, schema.LANE_CHANGE_LEFT: 25, schema.LANE_CHANGE_RIGHT: 25}
    assert "lane_change_left" in r.stderr
    r = invoke("window", d, s, "--out", w, "--neighbours", "mask")
    assert r.exit_code == 0, r.output
    b, idx, wm = load_windows(w)
    assert b.batch_size == 75 and wm["ghost_mode"] == "mask"
    assert idx[schema.SCENARIO_ID].to_list() == sc[schema.SCENARIO_ID].to_list()
    # lane-change-left windows end up left (local y < 0) of where they started
    left = b.maneuver.numpy() == schema.MANEUVERS.index(schema.LANE_CHANGE_LEFT)
    assert (b.fut_xy[left, -1, 1].numpy() < -1.0).all()


def test_workers_do_not_change_output(tmp_path):
    # two recordings, so the process pool really runs (one job runs in-process)
    parts = [lane_change_track("r", 1, 200, True), lane_change_track("q", 2, 260, False, frame0=20)]
    t = write_tracks(tmp_path / "tracks2.parquet", parts, [rec("r", 25.0, True), rec("q", 25.0, False)])
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    assert invoke("derive", t, "--out", a).exit_code == 0
    assert invoke("derive", t, "--out", b, "--workers", "2").exit_code == 0
    assert pl.read_parquet(a).equals(pl.read_parquet(b))
    assert io.read_meta(a) == io.read_meta(b)
    assert pl.read_parquet(a)[schema.RECORDING_ID].unique(maintain_order=True).to_list() == ["q", "r"]
    sa, sb = tmp_path / "sa.parquet", tmp_path / "sb.parquet"
    assert invoke("balance", a, "--out", sa, "--no-balance").exit_code == 0
    assert invoke("balance", a, "--out", sb, "--no-balance", "-j", "2").exit_code == 0
    assert pl.read_parquet(sa).equals(pl.read_parquet(sb))
    wa, wb = tmp_path / "wa.parquet", tmp_path / "wb.parquet"
    assert invoke("window", a, sa, "--out", wa).exit_code == 0
    assert invoke("window", a, sa, "--out", wb, "-j", "2").exit_code == 0
    assert pl.read_parquet(wa).equals(pl.read_parquet(wb))


def test_bad_input_one_line_exit_2_nothing_written(tmp_path):
    t = tracks(tmp_path)
    out = tmp_path / "out.parquet"
    cases = [
        ("derive", tmp_path / "missing.parquet", "--out", out),
        ("derive", t, "--out", out, "--polyorder", "5"),
        ("balance", t, "--out", out, "--ratio", "1:x:1"),
        ("window", t, t, "--out", out),  # tracks given as derived
    ]
    for args in cases:
        r = invoke(*args)
        assert r.exit_code == 2, (args, r.output)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
        assert "Traceback" not in r.output
        assert not out.exists()
    d = tmp_path / "d.parquet"
    invoke("derive", t, "--out", d)
    s = tmp_path / "s.parquet"
    invoke("balance", d, "--out", s, "--no-balance")
    r = invoke("window", d, s, "--out", out, "--rate-hz", "7")
    assert r.exit_code == 2 and "source rate 25 Hz is not an integer multiple of the model rate 7 Hz" in r.stderr
    assert not out.exists()
    assert np.isfinite(pl.read_parquet(d)[schema.SPEED_MPS].to_numpy()).all()


def test_a_bad_choice_is_the_configs_one_error_line_not_the_frameworks(tmp_path):
    """window --neighbours, balance --protocol, derive --polyorder: a value outside the config field's
    choices is one ``error:`` line naming the option, exit 2, nothing written (no usage box)."""
    t = tracks(tmp_path)
    d, s, out = tmp_path / "d.parquet", tmp_path / "s.parquet", tmp_path / "out.parquet"
    assert invoke("derive", t, "--out", d).exit_code == 0
    assert invoke("balance", d, "--out", s, "--no-balance").exit_code == 0
    for args, line in [
        (("window", d, s, "--out", out, "--neighbours", "copy"), "error: --neighbours must be ghost or mask, got 'copy'"),
        (("balance", d, "--out", out, "--protocol", "x"), "error: --protocol must be one of paper, cslstm, got 'x'"),
        (("derive", t, "--out", out, "--polyorder", "4"), "error: --polyorder must be 2 or 3, got 4"),
    ]:
        r = invoke(*args)
        assert (r.exit_code, r.stderr) == (2, line + "\n"), (args, r.output)
        assert not out.exists()


# ----------------------------------------------------------------------------------------------------
# Real US-101 (CommonRoad, 53 scenes of ~8 s at 10 Hz); skipped when the data is absent.
import pytest  # noqa: E402


@pytest.fixture(scope="module")
def us101_chain(us101_dir, tmp_path_factory):
    from xtrack.pipeline.balance import BalanceConfig, balance
    from xtrack.pipeline.derive import derive
    from xtrack.pipeline.ingest import ingest
    from xtrack.pipeline.window import window

    tmp = tmp_path_factory.mktemp("us101")
    t, d, s, w = (tmp / f"{n}.parquet" for n in ("tracks", "derived", "scen", "win"))
    ingest([us101_dir], "commonroad", t)
    report = derive(t, d)
    bmeta = balance(d, s, BalanceConfig(balance=False))
    window(d, s, w)
    return t, d, s, w, report, bmeta


def test_us101_derive_keeps_rows_and_bounds_are_rare(us101_chain):
    t, d, _, _, report, _ = us101_chain
    assert pl.scan_parquet(d).select(pl.len()).collect().item() == pl.scan_parquet(t).select(pl.len()).collect().item()
    tot = report["total"]
    assert tot["null_rows"] < 0.01 * tot["rows"]
    assert tot["exceed_a_lon"] + tot["exceed_yaw"] < 0.02 * tot["rows"]  # noisy data, but not mostly noise
    df = pl.read_parquet(d, columns=[schema.SPEED_MPS]).drop_nulls()
    assert 5.0 < df[schema.SPEED_MPS].mean() < 25.0  # congested freeway, m/s


def test_us101_splits_leak_free_and_labels_geometric(us101_chain):
    _, _, s, w, _, bmeta = us101_chain
    sc, meta = io.read_parquet(s)
    assert sc.height > 200 and meta["stage"] == "balance"
    per_track = sc.group_by(schema.RECORDING_ID, schema.TRACK_ID).agg(pl.col(schema.SPLIT).n_unique())
    assert (per_track[schema.SPLIT] == 1).all()
    # CommonRoad: the map index is the group, and every group lies in one split
    per_group = sc.group_by(schema.SPLIT_GROUP).agg(pl.col(schema.SPLIT).n_unique())
    assert (per_group[schema.SPLIT] == 1).all()
    assert per_group.height > 3
    b, idx, _ = load_windows(w)
    assert b.batch_size == sc.height
    y_end = b.fut_xy[:, -1, 1].numpy()
    man = b.maneuver.numpy()
    # a left change ends left of the start (local y < 0), a right one right of it, for nearly all windows
    assert (y_end[man == 1] < 0).mean() > 0.9 and (man == 1).sum() > 20
    assert (y_end[man == 2] > 0).mean() > 0.9 and (man == 2).sum() > 20


def test_us101_derived_speed_agrees_with_the_files_own_velocity(us101_chain):
    """Speeds re-derived from smoothed positions match CommonRoad's `velocity` (kept by ingest as vx/vy)."""
    t, d, _, _, _, _ = us101_chain
    key = [schema.RECORDING_ID, schema.TRACK_ID, schema.FRAME]
    src = pl.read_parquet(t, columns=key + [schema.VX_MPS, schema.VY_MPS])
    der = pl.read_parquet(d, columns=key + [schema.SPEED_MPS])
    j = src.join(der, on=key).drop_nulls()
    diff = (j[schema.SPEED_MPS] - (j[schema.VX_MPS] ** 2 + j[schema.VY_MPS] ** 2).sqrt()).abs()
    assert j.height > 0.95 * src.height
    assert diff.median() < 0.5  # m/s, the tolerance
    assert diff.quantile(0.9) < 0.5  # measured: median 0.02, 90th percentile 0.10 m/s
