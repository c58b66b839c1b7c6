"""Reliability, third round (issue 27): each class of hostile or damaged input is refused at one shared
check, with one line and exit 2, and nothing half-written. One section per class of the issue; each test
tries a variant of the case the issue reported (other files, other cut points, other values).
(Manifests, class 1, are tests/test_manifests.py.)"""

from __future__ import annotations

import contextlib
import random
import time
from pathlib import Path

import polars as pl
import pytest
from test_ingest_sumo import FCD_ROWS, write_xml
from typer.testing import CliRunner

from xtrack.cli.main import app
from xtrack.pipeline.errors import InputError
from xtrack.pipeline.ingest import ingest, sumo

runner = CliRunner()


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _error_line(err: str) -> str:
    """The one ``error:`` line of a failed command (warnings before it are fine), no traceback."""
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ----------------------------------------------------------------------------------------------------
# 2. SUMO FCD is parsed as XML: line layout, several elements per line and comments do not matter
def _fcd_text(tmp_path: Path) -> str:
    return write_xml(tmp_path / "ref.xml").read_text()


def _relayout(text: str, rng: random.Random) -> str:
    """The same XML with its elements regrouped onto lines at random (one line, two per line, ...)."""
    parts = [p.strip() for p in text.replace(">", ">\n").splitlines() if p.strip()]
    head, body = parts[0], parts[1:]
    out, i = [head], 0
    while i < len(body):
        k = rng.randint(1, 4)
        out.append(rng.choice([" ", "", "\t"]).join(body[i:i + k]))
        i += k
    return "\n".join(out) if rng.random() < 0.5 else "".join(out)  # without any newline: one line


def test_fcd_layout_does_not_change_what_is_read(tmp_path):
    ref = sumo.read_fcd(write_xml(tmp_path / "ref.xml"))
    assert ref.height == len(FCD_ROWS)
    rng = random.Random(2)
    for case in range(6):
        p = tmp_path / f"fcd{case}.xml"
        p.write_text(_relayout(_fcd_text(tmp_path), rng))
        assert sumo.read_fcd(p).equals(ref), (case, p.read_text()[:200])
    one = tmp_path / "one_line.xml"
    one.write_text(_fcd_text(tmp_path).replace("\n", ""))  # no newline at all, not even at the end
    assert sumo.read_fcd(one).equals(ref)


def test_fcd_comments_and_cdata_hold_no_vehicles(tmp_path):
    text = _fcd_text(tmp_path)
    ghost = '<vehicle id="ghost" x="1" y="2" angle="90" type="car" speed="1" pos="1" lane="lower_0"/>'
    text = text.replace("</timestep>", f"<!-- {ghost} --></timestep>", 1)
    text = text.replace('<timestep time="0.04">', f'<!--\n{ghost}\n--><timestep time="0.04">')
    p = tmp_path / "commented.xml"
    p.write_text(text)
    df = sumo.read_fcd(p)
    assert df.height == len(FCD_ROWS) and "ghost" not in df["id"].to_list()


@pytest.mark.parametrize("decl", [
    '<!DOCTYPE fcd-export [<!ENTITY a "aaaaaaaaaa">]>',
    '<!DOCTYPE fcd-export [<!ENTITY a "aa"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">'
    '<!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;"><!ENTITY d "&c;&c;&c;&c;&c;&c;&c;&c;&c;&c;">]>',
    '<!DOCTYPE fcd-export [<!ENTITY x SYSTEM "file:///etc/passwd">]>',
    '<!DOCTYPE fcd-export [<!ENTITY % p SYSTEM "http://example.invalid/x.dtd"> %p;]>',
])
def test_xml_entity_declarations_are_refused_at_once(tmp_path, decl):
    text = _fcd_text(tmp_path).replace("\n", "\n" + decl + "\n", 1).replace('id="veh1"', 'id="&a;"', 1)
    p = tmp_path / "ent.xml"
    p.write_text(text)
    t = time.perf_counter()
    with pytest.raises(InputError, match="entity"):
        sumo.read_fcd(p)
    cr = tmp_path / "scene.xml"  # the CommonRoad reader shares the check
    cr.write_text('<?xml version="1.0"?>\n' + decl.replace("fcd-export", "commonRoad") + '\n<commonRoad/>\n')
    with pytest.raises(InputError, match="entity"):
        ingest([cr], "commonroad", tmp_path / "t.parquet")
    assert time.perf_counter() - t < 2.0


def test_fcd_cut_anywhere_is_refused(tmp_path):
    text = _fcd_text(tmp_path).encode()
    rng = random.Random(22)
    cuts = sorted(rng.sample(range(60, len(text) - 2), 8)) + [len(text) - len(b"</fcd-export>\n")]
    for cut in cuts:
        p = tmp_path / f"cut{cut}.xml"
        p.write_bytes(text[:cut])
        res = runner.invoke(app, ["ingest", str(p), "--format", "sumo", "--out", str(tmp_path / f"t{cut}.parquet")])
        assert res.exit_code == 2, (cut, res.output)
        assert "cut short" in _one_line(res.stderr)
        assert not (tmp_path / f"t{cut}.parquet").exists()


# ----------------------------------------------------------------------------------------------------
# 8. Frames that go backwards within a track are refused for every reader (one check on the rows in the
# order the source lists them; the dispatcher sorts after it)
DATA = Path(__file__).parent / "data"


def _swap_lines(text: str, a: int, b: int) -> str:
    lines = text.splitlines(keepends=True)
    lines[a], lines[b] = lines[b], lines[a]
    return "".join(lines)


def _backwards_highd(tmp: Path) -> Path:
    for f in (DATA / "highd").glob("07_*"):
        (tmp / f.name).write_text(f.read_text())
    (tmp / "07_tracks.csv").write_text(_swap_lines((tmp / "07_tracks.csv").read_text(), 1, 3))
    return tmp / "07_tracks.csv"


def _backwards_ngsim(tmp: Path, csv: bool) -> Path:
    from test_ingest_ngsim import VEHICLES, write_csv, write_text

    rows = list(VEHICLES)
    rows[7], rows[8] = rows[8], rows[7]  # vehicle 3: frames 100, 102, 101
    return write_csv(tmp / "ng.csv", rows, other_location=False) if csv else write_text(tmp / "ng.txt", rows)


def _backwards_sumo(tmp: Path, parquet: bool) -> Path:
    from test_ingest_sumo import write_parquet

    later = [(0.08, *r[1:]) for r in FCD_ROWS if r[0] == 0.04]
    rows = [r for r in FCD_ROWS if r[0] == 0.0] + later + [r for r in FCD_ROWS if r[0] == 0.04]
    if not parquet:  # timesteps 0.00, 0.08, 0.04 in the file: written in that order
        text = write_xml(tmp / "ok.xml", FCD_ROWS + later).read_text()
        a, b = text.index('<timestep time="0.04">'), text.index('<timestep time="0.08">')
        end = text.index("</timestep>", b) + len("</timestep>")
        text = text[:a] + text[b:end] + text[a:b] + text[end:]
        (tmp / "fcd.xml").write_text(text)
        return tmp / "fcd.xml"
    import test_ingest_sumo as t

    saved = t.FCD_ROWS
    t.FCD_ROWS = rows
    try:
        return write_parquet(tmp / "fcd.parquet")
    finally:
        t.FCD_ROWS = saved


def _backwards_commonroad(tmp: Path) -> Path:
    text = (DATA / "commonroad" / "USA_US101-8_2_T-1.xml").read_text()
    i = text.index("<trajectory>")
    j = text.index("<exact>2</exact>", i)
    k = text.index("<exact>3</exact>", j)
    text = text[:j] + "<exact>3</exact>" + text[j + 16:k] + "<exact>2</exact>" + text[k + 16:]
    p = tmp / "USA_US101-8_2_T-1.xml"
    p.write_text(text)
    return p


def _backwards_mcap(tmp: Path) -> Path:
    """An xtrack mcap whose /tracks messages of two frames are swapped in the file."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from xtrack.pipeline.export.mcap import write_mcap
    from xtrack.pipeline.io import read_parquet, recordings

    src = tmp / "src.parquet"
    ingest([DATA / "highd" / "07_tracks.csv"], "highd", src)
    df, meta = read_parquet(src)
    good = write_mcap(df, recordings(meta), tmp / "good.mcap")
    with open(good, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = list(r.iter_messages(log_time_order=False))
        metas = list(r.iter_metadata())
    tracks = [i for i, (_, c, _) in enumerate(msgs) if c.topic.startswith("/tracks")]
    msgs[tracks[0]], msgs[tracks[1]] = msgs[tracks[1]], msgs[tracks[0]]
    out = tmp / "back.mcap"
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="xtrack")
        sids = {s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        cids = {c.id: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
                for c in summary.channels.values()}
        for _, c, m in msgs:
            w.add_message(cids[c.id], log_time=m.log_time, data=m.data, publish_time=m.publish_time)
        for m in metas:
            w.add_metadata(m.name, m.metadata)
        w.finish()
    return out


def _backwards_mat(tmp: Path) -> Path:
    """A CS-LSTM .mat (issue 25's reader) whose second vehicle lists frames 0..39 with 20 and 21 swapped."""
    import numpy as np
    import scipy.io

    row = np.zeros((1, 47))
    row[0, :8] = [1, 1, 31, 6, 100, 1, 1, 1]
    f = np.arange(40.0)
    back = f.copy()
    back[[20, 21]] = back[[21, 20]]
    cells = np.empty((1, 2), dtype=object)
    cells[0, 0] = np.stack([f, np.full(40, 6.0), 4 * f])
    cells[0, 1] = np.stack([back, np.full(40, 18.0), 4 * back])
    p = tmp / "TrainSet.mat"
    scipy.io.savemat(p, {"traj": row, "tracks": cells})
    return p


@pytest.mark.parametrize("fmt,make", [
    ("highd", _backwards_highd), ("ngsim", lambda t: _backwards_ngsim(t, False)),
    ("ngsim", lambda t: _backwards_ngsim(t, True)), ("sumo", lambda t: _backwards_sumo(t, False)),
    ("sumo", lambda t: _backwards_sumo(t, True)), ("commonroad", _backwards_commonroad), ("mcap", _backwards_mcap),
    ("cslstm-mat", _backwards_mat),
], ids=["highd", "ngsim_text", "ngsim_csv", "sumo_xml", "sumo_parquet", "commonroad", "mcap", "cslstm_mat"])
def test_frames_that_go_backwards_are_refused_by_every_reader(fmt, make, tmp_path):
    src = make(tmp_path)
    out = tmp_path / "tracks.parquet"
    res = runner.invoke(app, ["ingest", str(src), "--format", fmt, "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "backwards" in _one_line(res.stderr)
    assert not out.exists()


def test_time_major_sources_still_ingest_sorted(tmp_path):
    """SUMO lists vehicles per timestep; the tracks table is sorted by (recording, track, frame)."""
    out = tmp_path / "t.parquet"
    ingest([write_xml(tmp_path / "fcd.xml")], "sumo", out)
    df = pl.read_parquet(out)
    assert df.select("track_id", "frame").rows() == sorted(df.select("track_id", "frame").rows())


# ----------------------------------------------------------------------------------------------------
# 9. Frame rates are validated once, for every source: a finite number of 1..1000 Hz
def _ingest_refused(src: Path, fmt: str, tmp: Path, *needles: str) -> None:
    out = tmp / f"t_{src.stem}.parquet"
    res = runner.invoke(app, ["ingest", str(src), "--format", fmt, "--out", str(out)])
    assert res.exit_code == 2, res.output
    line = _one_line(res.stderr)
    for n in needles:
        assert n in line, line
    assert not out.exists()


@pytest.mark.parametrize("rate", [float("nan"), "fast", 0.0, -10.0, 1e-300, 1e300, 5000.0])
def test_mcap_frame_rate_refused(rate, tmp_path):
    from xtrack.pipeline.export.mcap import write_mcap
    from xtrack.pipeline.io import read_parquet, recordings

    src = tmp_path / "src.parquet"
    ingest([DATA / "highd" / "07_tracks.csv"], "highd", src)
    df, meta = read_parquet(src)
    recs = recordings(meta)
    recs["07"].frame_rate_hz = rate
    _ingest_refused(write_mcap(df, recs, tmp_path / "r.mcap"), "mcap", tmp_path, "frame rate")


@pytest.mark.parametrize("step", ["1e-300", "1e300", "0.0000001", "5"])
def test_commonroad_time_step_size_refused(step, tmp_path):
    text = (DATA / "commonroad" / "USA_US101-8_2_T-1.xml").read_text().replace('timeStepSize="0.1"',
                                                                            f'timeStepSize="{step}"')
    p = tmp_path / "USA_US101-8_2_T-1.xml"
    p.write_text(text)
    _ingest_refused(p, "commonroad", tmp_path, "frame rate")


@pytest.mark.parametrize("rate", ["1e-300", "0.5", "5000", "1e-320"])
def test_highd_frame_rate_refused(rate, tmp_path):
    for f in (DATA / "highd").glob("07_*"):
        (tmp_path / f.name).write_text(f.read_text())
    rm = tmp_path / "07_recordingMeta.csv"
    head, row = rm.read_text().splitlines()[:2]
    cols = head.split(",")
    vals = row.split(",")
    vals[cols.index("frameRate")] = rate
    rm.write_text(head + "\n" + ",".join(vals) + "\n")
    _ingest_refused(tmp_path / "07_tracks.csv", "highd", tmp_path, "frame rate")


def test_sumo_time_step_of_two_seconds_refused(tmp_path):
    rows = [(t * 50, *r[1:]) for r in FCD_ROWS for t in [r[0]]]  # timesteps 0 and 2 s: 0.5 Hz
    _ingest_refused(write_xml(tmp_path / "slow.xml", rows), "sumo", tmp_path, "frame rate 0.5 Hz")


# ----------------------------------------------------------------------------------------------------
# 11. No traceback for bad input: integer overflows in every reader, crafted metadata, huge seeds, a bad
# optimiser, 255-byte names, a full disk / file-size limit
def _overflow_ngsim(tmp: Path) -> Path:
    from test_ingest_ngsim import VEHICLES, write_text

    rows = [list(r) for r in VEHICLES]
    rows[4][10] = 99999999999  # Lane_ID
    return write_text(tmp / "ng.txt", [tuple(r) for r in rows])


def _overflow_sumo(tmp: Path, what: str) -> Path:
    rows = [list(r) for r in FCD_ROWS]
    if what == "time":
        rows += [[1e300, *r[1:]] for r in rows[:3]]
    else:
        rows[2][8] = "upper_4294967296"
    return write_xml(tmp / f"fcd_{what}.xml", [tuple(r) for r in rows])


def _overflow_commonroad(tmp: Path, step: str) -> Path:
    text = (DATA / "commonroad" / "USA_US101-8_2_T-1.xml").read_text()
    i = text.index("<exact>2</exact>", text.index("<trajectory>"))
    p = tmp / "USA_US101-8_2_T-1.xml"
    p.write_text(text[:i] + f"<exact>{step}</exact>" + text[i + 16:])
    return p


@pytest.mark.parametrize("fmt,make", [
    ("ngsim", _overflow_ngsim), ("sumo", lambda t: _overflow_sumo(t, "time")),
    ("sumo", lambda t: _overflow_sumo(t, "lane")), ("commonroad", lambda t: _overflow_commonroad(t, "1e19")),
    ("commonroad", lambda t: _overflow_commonroad(t, "9e18")),
], ids=["ngsim_lane", "sumo_time", "sumo_lane", "commonroad_1e19", "commonroad_9e18"])
def test_integer_overflows_are_one_line(fmt, make, tmp_path):
    _ingest_refused(make(tmp_path), fmt, tmp_path)


@pytest.mark.parametrize("raw", [b"not json {", b"[1, 2, 3]", b'"a string"', b'{"stage": 3}',
                                 b'{"stage": "ingest", "recordings": []}',
                                 b'{"stage": "ingest", "recordings": {"07": {"recording_id": "07", '
                                 b'"frame_rate_hz": "fast", "y_axis_up": false, "source_format": "highd"}}}',
                                 b'{"stage": "ingest", "recordings": {"07": {"recording_id": "07", '
                                 b'"frame_rate_hz": 25, "y_axis_up": false, "source_format": "highd", "evil": 1}}}'])
def test_crafted_parquet_metadata_is_one_line(raw, tmp_path):
    import pyarrow.parquet as pq

    src = tmp_path / "good.parquet"
    ingest([DATA / "highd" / "07_tracks.csv"], "highd", src)
    t = pq.read_table(src)
    bad = tmp_path / "tracks.parquet"
    pq.write_table(t.replace_schema_metadata({b"xtrack": raw}), bad)
    res = runner.invoke(app, ["derive", str(bad), "--out", str(tmp_path / "d.parquet")])
    assert res.exit_code == 2, res.output
    assert "metadata" in _one_line(res.stderr)
    assert not (tmp_path / "d.parquet").exists()


HUGE = str(2**70)


def test_huge_seeds_and_unknown_optimiser_are_one_line(stage_artifacts, tmp_path):
    a = {k: str(v) for k, v in stage_artifacts.items()}
    cases = [
        (["train", a["windows"], "--seed", HUGE, "--out", str(tmp_path / "r1")], "--seed"),
        (["train", a["windows"], "--optimizer", "sgd", "--out", str(tmp_path / "r2")], "--optimizer"),
        (["train", a["windows"], "--epochs", HUGE, "--out", str(tmp_path / "r3")], "--epochs"),
        (["train", a["windows"], "--lr", "1e300", "--out", str(tmp_path / "r4")], "--lr"),
        (["train", a["windows"], "--weight-decay", "1e300", "--out", str(tmp_path / "r5")], "--weight-decay"),
        (["train", a["windows"], "--grad-clip", "1e39", "--out", str(tmp_path / "r6")], "--grad-clip"),
        (["train", a["windows"], "--epoch-steps", HUGE, "--out", str(tmp_path / "r7")], "--epoch-steps"),
        (["train", a["windows"], "--nproc", HUGE, "--out", str(tmp_path / "r8")], "--nproc"),
        (["balance", a["derived"], "--seed", HUGE, "--out", str(tmp_path / "s.parquet")], "--seed"),
        (["balance", a["derived"], "--folds", HUGE, "--out", str(tmp_path / "s.parquet")], "--folds"),
        (["simulate", "--seed", str(2**31), "--out", str(tmp_path / "sim")], "--seed"),
        (["simulate", "--hours", "1", "--seed", str(2**31 - 2), "--out", str(tmp_path / "sim")], "--seed"),
        (["run", "--source", str(DATA / "highd"), "--format", "highd", "--models", "cv", "--seed", HUGE,
          "--workdir", str(tmp_path / "wd")], "--seed"),
        (["crossval", a["derived"], "--models", "cv", "--seed", HUGE, "--workdir", str(tmp_path / "cv")], "--seed"),
        (["demo", "--models", "cv", "--seed", HUGE, "--workdir", str(tmp_path / "demo")], "--seed"),
    ]
    for args, opt in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert opt in _one_line(res.stderr), args
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing created


def test_names_of_255_bytes_are_written_and_longer_ones_refused(stage_artifacts, tmp_path):
    name = "é" * 60 + "x" * (255 - 120 - len(".parquet")) + ".parquet"
    assert len(name.encode()) == 255
    for args in (["derive", str(stage_artifacts["tracks"])], ["predict", "cv", str(stage_artifacts["windows"])]):
        res = runner.invoke(app, [*args, "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        assert pl.read_parquet(tmp_path / name).height
        res = runner.invoke(app, [*args, "--out", str(tmp_path / name)])  # replaced, temp name found
        assert res.exit_code == 0, res.output
        (tmp_path / name).unlink()
        res = runner.invoke(app, [*args, "--out", str(tmp_path / ("y" + name))])
        assert res.exit_code == 2 and "255 bytes" in _one_line(res.stderr), res.output
    assert list(tmp_path.iterdir()) == []


def test_file_size_limit_is_one_line_and_nothing_is_left(stage_artifacts, tmp_path):
    """``ulimit -f``: the write fails (EFBIG); the output and its temporary are absent."""
    import resource
    import subprocess
    import sys

    out = tmp_path / "derived.parquet"
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096)); "
            "from xtrack.cli.main import app; sys.argv = ['xtrack'] + sys.argv[1:]; app()")
    r = subprocess.run([sys.executable, "-c", code, "derive", str(stage_artifacts["tracks"]), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    line = _one_line("\n".join(ln for ln in r.stderr.splitlines() if ln.startswith("error:")))
    assert str(out) in line and "ulimit -f" in line
    assert list(tmp_path.iterdir()) == []
    assert resource.getrlimit(resource.RLIMIT_FSIZE)[0] == resource.RLIM_INFINITY  # (only the child had it)


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"),
                                 RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos "
                                              "64 vs 0: file write failed, No space left on device"),
                                 OSError("Error writing bytes to file. Detail: [errno 122] Disk quota exceeded")])
def test_disk_full_in_any_library_is_an_input_error_naming_the_output(exc, tmp_path):
    from xtrack.pipeline import io

    out = tmp_path / "x.parquet"
    with pytest.raises(InputError, match="nothing was written") as e:
        with io.atomic_path(out) as tmp:
            tmp.write_bytes(b"half")
            raise exc
    assert str(out) in str(e.value)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------------
# 7. An input replaced, rewritten or deleted while a stage reads it: the stage fails, nothing is written
# (io.check_output notes each input's identity; atomic_path compares it before every rename)
def _tamper(how: str):
    import os
    import shutil

    def act(p: Path) -> None:
        if how == "replace":  # a new file renamed over it (a new inode)
            shutil.copy(p, p.with_name(p.name + ".new"))
            os.replace(p.with_name(p.name + ".new"), p)
        elif how == "rewrite":  # the same inode, new bytes
            data = p.read_bytes()
            time.sleep(0.01)
            p.write_bytes(data)
        else:
            p.unlink()
    return act


@pytest.mark.parametrize("how", ["replace", "rewrite", "delete"])
@pytest.mark.parametrize("stage", ["ingest", "derive", "balance", "window", "train", "predict", "evaluate"])
def test_input_changed_while_a_stage_runs_writes_nothing(stage, how, stage_artifacts, tmp_path, monkeypatch):
    import shutil

    from test_train_predict_evaluate import MODEL

    import xtrack.pipeline.ingest as ingest_mod
    from xtrack.pipeline import io

    a = {k: tmp_path / v.name for k, v in stage_artifacts.items() if k not in ("dir", "run")}
    for k, v in stage_artifacts.items():
        if k not in ("dir", "run"):
            shutil.copy(v, a[k])
    src = tmp_path / "highd"
    shutil.copytree(DATA / "highd", src)
    out = tmp_path / ("out" if stage in ("train", "evaluate") else "out.parquet")
    args, victim = {
        "ingest": (["ingest", str(src / "07_tracks.csv"), "--format", "highd"], src / "07_tracks.csv"),
        "derive": (["derive", str(a["tracks"])], a["tracks"]),
        "balance": (["balance", str(a["derived"])], a["derived"]),
        "window": (["window", str(a["derived"]), str(a["scenarios"])], a["scenarios"]),
        "train": (["train", str(a["windows"]), "--model", MODEL, "--epochs", "1"], a["windows"]),
        "predict": (["predict", "cv", str(a["windows"])], a["windows"]),
        "evaluate": (["evaluate", str(a["cv"]), "--windows", str(a["windows"])], a["cv"]),
    }[stage]
    real, act = io.hash_file, _tamper(how)

    def hash_then_tamper(p, *args, **kw):  # the stage has read (or is reading) its input: change it now
        h = real(p, *args, **kw)
        if Path(p) == victim and victim.exists():
            act(victim)
        return h

    monkeypatch.setattr(io, "hash_file", hash_then_tamper)
    monkeypatch.setattr(ingest_mod, "hash_file", hash_then_tamper)
    if stage == "evaluate":  # evaluate hashes the windows, not the predictions: read them, then change them
        from xtrack.pipeline import evaluate as ev
        real_read = ev._read_predictions

        def read_then_tamper(paths):
            df = real_read(paths)
            act(victim)
            return df
        monkeypatch.setattr(ev, "_read_predictions", read_then_tamper)
    res = runner.invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    line = _error_line(res.stderr)
    problem = line.split(str(victim), 1)[-1]
    assert str(victim) in line, line
    gone = ("deleted", "not found", "No such file")  # (wherever the stage noticed first)
    assert any(g in problem for g in gone) if how == "delete" else "changed" in problem, line
    written = [] if not out.exists() else [p.name for p in out.iterdir()] if out.is_dir() else [out.name]
    assert not [w for w in written if w in ("out.parquet", "best.pt", "last.pt", "metrics.json", "metrics.md")]
    if stage != "train":  # (train's run directory holds its config from the start: what a resume reads)
        assert not out.exists(), written


# ----------------------------------------------------------------------------------------------------
# 5. Corruption is refused: mcap chunks and data section CRC-checked, decompression bounded (3.);
# a checkpoint whose zip CRC fails is refused before torch loads it
def _good_mcap(tmp: Path) -> Path:
    from xtrack.pipeline.export.mcap import write_mcap
    from xtrack.pipeline.io import read_parquet, recordings

    src = tmp / "src.parquet"
    ingest([DATA / "highd" / "07_tracks.csv", DATA / "highd" / "08_tracks.csv"], "highd", src)
    df, meta = read_parquet(src)
    return write_mcap(df, recordings(meta), tmp / "good.mcap")


def _data_section(path: Path) -> tuple[int, int]:
    """(first, last) byte offsets of the records between the header and DataEnd."""
    from mcap.records import DataEnd, Header
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        r = StreamReader(f, emit_chunks=True)
        start = end = None
        for rec in r.records:
            if isinstance(rec, Header):
                start = f.tell()
            if isinstance(rec, DataEnd):
                return start, f.tell() - 9 - 4 - 8  # the DataEnd record itself is not covered
    raise AssertionError(end)


def test_mcap_bit_flips_anywhere_in_the_data_are_refused(tmp_path):
    good = _good_mcap(tmp_path)
    data = bytearray(good.read_bytes())
    lo, hi = _data_section(good)
    rng = random.Random(5)
    for k, pos in enumerate(rng.sample(range(lo, hi), 10)):
        bad = bytearray(data)
        bad[pos] ^= 1 << rng.randrange(8)
        p = tmp_path / f"flip{k}.mcap"
        p.write_bytes(bytes(bad))
        res = runner.invoke(app, ["ingest", str(p), "--format", "mcap", "--out", str(tmp_path / f"t{k}.parquet")])
        assert res.exit_code == 2, (pos, res.output)
        _one_line(res.stderr)
        assert not (tmp_path / f"t{k}.parquet").exists()


@pytest.mark.parametrize("size,declared", [(300 << 20, None), (8 << 20, 1 << 40), (8 << 20, 1000)])
def test_mcap_decompression_is_bounded(size, declared, tmp_path):
    """A chunk that decompresses beyond the cap, or to another size than it declares, is refused before
    (or while) decompressing, at once and without a memory error."""
    import zlib
    from dataclasses import replace

    import zstandard
    from mcap.records import Chunk
    from mcap.writer import Writer

    p = tmp_path / "bomb.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="xtrack")
        w.finish()
    raw = p.read_bytes()
    zeros = bytes(size)
    chunk = Chunk(message_start_time=0, message_end_time=0, uncompressed_size=declared or size,
                  uncompressed_crc=zlib.crc32(zeros), compression="zstd",
                  data=zstandard.ZstdCompressor().compress(zeros))
    from mcap.data_stream import RecordBuilder

    b = RecordBuilder()
    replace(chunk).write(b)
    head_end = 8 + 1 + 8 + int.from_bytes(raw[9:17], "little")  # magic + the header record
    p.write_bytes(raw[:head_end] + b.end() + raw[head_end:])
    t = time.perf_counter()
    res = runner.invoke(app, ["ingest", str(p), "--format", "mcap", "--out", str(tmp_path / "t.parquet")])
    assert res.exit_code == 2, res.output
    assert "chunk" in _one_line(res.stderr) and time.perf_counter() - t < 20


def test_checkpoint_with_a_failing_crc_is_refused(stage_artifacts, tmp_path):
    import zipfile

    src = stage_artifacts["run"] / "best.pt"
    with zipfile.ZipFile(src) as z:
        info = next(i for i in z.infolist() if i.filename.endswith("/data/0"))
    data = bytearray(src.read_bytes())
    rng = random.Random(6)
    for k in range(4):
        bad = bytearray(data)
        off = info.header_offset  # the local header: 30 bytes, then its own name and extra field
        start = off + 30 + int.from_bytes(data[off + 26:off + 28], "little") + int.from_bytes(data[off + 28:off + 30],
                                                                                             "little")
        pos = start + rng.randrange(info.compress_size)
        bad[pos] ^= 1 << rng.randrange(8)
        run = tmp_path / f"run{k}"
        run.mkdir()
        (run / "best.pt").write_bytes(bytes(bad))
        res = runner.invoke(app, ["predict", str(run), str(stage_artifacts["windows"]), "--out",
                                  str(tmp_path / f"p{k}.parquet")])
        assert res.exit_code == 2, res.output
        assert "CRC" in _one_line(res.stderr)
        assert not (tmp_path / f"p{k}.parquet").exists()


# ----------------------------------------------------------------------------------------------------
# 3. Bounded work from small inputs: simulation settings bounded before anything runs; a recording too
# large for the memory available is refused, not a crash (mcap decompression: class 5 above)
def _sim_record(tmp: Path, **over) -> Path:
    import json
    from dataclasses import replace

    from xtrack.pipeline.sim.config import SimConfig
    from xtrack.pipeline.sim.run import SIMULATION_FORMAT

    cfg = replace(SimConfig(minutes=0.1), **{k: v for k, v in over.items() if k in SimConfig.__dataclass_fields__})
    d = {"format": SIMULATION_FORMAT, "sumo": "Eclipse SUMO sumo 1.28.0", "config": cfg.to_json()}
    d["config"].update(over)  # (values a dataclass would not hold, e.g. NaN, go in as written)
    p = tmp / "01_simulation.json"
    p.write_text(json.dumps(d))
    return p


@pytest.mark.parametrize("setting,value", [
    ("warmup_s", 1e12), ("flow_per_lane_veh_h", 1e9), ("minutes", 1e6), ("ramp_flow_veh_h", 1e9),
    ("seed", 2**31), ("speed_limit_mps", float("nan")), ("lane_width_m", -3.5), ("warmup_s", -1.0),
    ("tau_s", float("inf")), ("road_length_m", 1e9), ("frame_rate_hz", 1000), ("lc_cooperative", 5.0),
])
def test_simulation_settings_are_bounded_before_anything_runs(setting, value, tmp_path):
    cfg = _sim_record(tmp_path, **{setting: value})
    out = tmp_path / "sim"
    t = time.perf_counter()
    res = runner.invoke(app, ["simulate", "--config", str(cfg), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert setting in _one_line(res.stderr) and time.perf_counter() - t < 10
    assert not out.exists()


@pytest.mark.parametrize("args,opt", [(["--minutes", "1e9"], "--minutes"), (["--minutes", "nan"], "--minutes"),
                                      (["--frame-rate", "0"], "--frame-rate"), (["--lanes", "99"], "--lanes"),
                                      (["--hours", "1e9"], "--hours")])
def test_simulate_options_are_bounded(args, opt, tmp_path):
    res = runner.invoke(app, ["simulate", *args, "--out", str(tmp_path / "sim")])
    assert res.exit_code == 2, res.output
    assert opt in _one_line(res.stderr)
    assert not (tmp_path / "sim").exists()


def _constant_rows(path: Path, n: int) -> Path:
    """A tracks artifact of ``n`` identical rows in one recording: a few MB on disk, n x 24 values in memory."""
    from xtrack.pipeline import io, schema
    from xtrack.pipeline.schema import RecordingMeta

    one = {schema.RECORDING_ID: "r", schema.TRACK_ID: 1, schema.FRAME: 5, schema.T_S: 0.5, schema.X_M: 1.0,
           schema.Y_M: 2.0, schema.LENGTH_M: 4.5, schema.WIDTH_M: 1.8, schema.VEHICLE_CLASS: "car",
           schema.LANE_ID: 1, schema.DRIVING_DIR_RAD: 0.0}
    part = 1_000_000
    df = pl.select([pl.repeat(one.get(c.name), part, dtype=c.dtype).alias(c.name) for c in schema.TRACKS])
    meta = {"stage": "ingest", "recordings": {"r": RecordingMeta("r", 10.0, True, "x").to_json()}}
    with io.ParquetStreamWriter(path, meta, row_group_size=part) as w:
        for _ in range(n // part):
            w.write(df)
    return path


def test_derive_refuses_a_recording_too_large_for_the_memory_cap(stage_artifacts, tmp_path):
    """Under a 3 GiB address-space cap (``ulimit -v``), a 6 M-row recording of constant rows (a few MB on
    disk, ~3.6 GB to derive) is refused with exit 2 before it is read; a small one derives."""
    import subprocess
    import sys

    big = _constant_rows(tmp_path / "const.parquet", 6_000_000)
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, resource.RLIM_INFINITY)); "
            "from xtrack.cli.main import app; sys.argv = ['xtrack'] + sys.argv[1:]; app()")
    for src, rc in ((big, 2), (stage_artifacts["tracks"], 0)):
        out = tmp_path / f"d_{src.stem}.parquet"
        r = subprocess.run([sys.executable, "-c", code, "derive", str(src), "--out", str(out)], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == rc, r.stderr
        if rc == 2:
            assert "needs about" in _error_line(r.stderr) and not out.exists()
        else:
            assert out.exists()


# ----------------------------------------------------------------------------------------------------
# 6. A checkpoint records the window geometry it was trained on; predict refuses windows of another
def _windows_at(stage_artifacts, tmp: Path, rate: str = "5", history: str = "3") -> Path:
    scen, win = tmp / f"s_{rate}_{history}.parquet", tmp / f"w_{rate}_{history}.parquet"
    res = runner.invoke(app, ["balance", str(stage_artifacts["derived"]), "--out", str(scen), "--no-balance",
                              "--segment-s", "10", "--stride-s", "0.4", "--history-s", history, "--split", "5:2:1"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["window", str(stage_artifacts["derived"]), str(scen), "--out", str(win), "--rate-hz", rate])
    assert res.exit_code == 0, res.output
    return win


@pytest.mark.parametrize("rate,history", [("10", "3"), ("5", "2"), ("2", "3")])
@pytest.mark.parametrize("model", ["run", "pretrained"])
def test_predict_refuses_windows_of_another_geometry(model, rate, history, stage_artifacts, tmp_path):
    from xtrack.pipeline import io
    from xtrack.pipeline.checkpoint import PRETRAINED_DIR

    shipped = io.hash_file(PRETRAINED_DIR / "best.pt")
    src = str(stage_artifacts["run"]) if model == "run" else "pretrained"
    ok = runner.invoke(app, ["predict", src, str(stage_artifacts["windows"]), "--split", "all", "--out",
                             str(tmp_path / "ok.parquet")])
    assert ok.exit_code == 0, ok.output  # the geometry it was trained on (the shipped model: 5 Hz, 16 / 25, 9)
    win = _windows_at(stage_artifacts, tmp_path, rate, history)
    res = runner.invoke(app, ["predict", src, str(win), "--split", "all", "--out", str(tmp_path / "p.parquet")])
    assert res.exit_code == 2, res.output
    line = _one_line(res.stderr)
    assert "do not fit the model" in line and f"{float(rate):g} Hz" in line and "5 Hz" in line
    assert not (tmp_path / "p.parquet").exists()
    assert io.hash_file(PRETRAINED_DIR / "best.pt") == shipped  # (its bytes are not changed)


def test_checkpoints_record_their_geometry(stage_artifacts):
    from xtrack.pipeline.checkpoint import LEGACY_WINDOW, PRETRAINED_DIR, checkpoint_geometry, load_checkpoint

    ck = load_checkpoint(stage_artifacts["run"] / "best.pt")
    assert ck["window"] == {"rate_hz": 5.0, "t_hist": 16, "t_fut": 25, "slots": 9}
    assert "window" not in load_checkpoint(PRETRAINED_DIR / "best.pt")  # predates the field ...
    assert checkpoint_geometry(load_checkpoint(PRETRAINED_DIR / "best.pt")) == LEGACY_WINDOW  # ... its defaults


# ----------------------------------------------------------------------------------------------------
# 13. Same inputs, same bytes: checkpoints and metrics.parquet of a retrain with the same seed; the
# content of viz's recording (rerun's own chunk / row ids aside: rerun 0.41 draws them from the clock)
def test_retrain_with_the_same_seed_gives_the_same_bytes(stage_artifacts, tmp_path):
    from test_train_predict_evaluate import MODEL

    from xtrack.pipeline import io

    runs = [tmp_path / "a" / "run", tmp_path / "b" / "other_name"]
    for r in runs:
        res = runner.invoke(app, ["train", str(stage_artifacts["windows"]), "--model", MODEL, "--epochs", "2",
                                  "--seed", "3", "--device", "cpu", "--out", str(r)])
        assert res.exit_code == 0, res.output
    for f in ("best.pt", "last.pt", "metrics.parquet", "train_config.json"):
        assert (runs[0] / f).read_bytes() == (runs[1] / f).read_bytes(), f
    assert "seconds" not in pl.read_parquet(runs[0] / "metrics.parquet").columns
    p = [tmp_path / f"p{i}.parquet" for i in range(2)]
    for r, q in zip(runs, p):
        assert runner.invoke(app, ["predict", str(r), str(stage_artifacts["windows"]), "--name", "m", "--out",
                                   str(q)]).exit_code == 0
    assert io.read_meta(p[0])["source"]["checkpoint"] == io.read_meta(p[1])["source"]["checkpoint"]


def _rrd_content(path: Path) -> list:
    from rerun.chunk import RrdReader

    out = []
    for c in RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        keep = [i for i, f in enumerate(rb.schema) if f.name != "rerun.controls.RowId"]
        out.append((c.entity_path, rb.schema.names, [rb.column(i).to_pylist() for i in keep]))
    return sorted(out, key=lambda e: (e[0], str(e[1]), str(e[2])))


def test_viz_writes_the_same_content_each_run(stage_artifacts, tmp_path):
    outs = [tmp_path / "a.rrd", tmp_path / "b.rrd"]
    for o in outs:
        res = runner.invoke(app, ["viz", "--windows", str(stage_artifacts["windows"]), "--predictions",
                                  str(stage_artifacts["cv"]), "--out", str(o)])
        assert res.exit_code == 0, res.output
    a, b = (_rrd_content(o) for o in outs)
    assert a == b
    assert not any("log_time" in names or "log_tick" in names for _, names, _ in a)


# ----------------------------------------------------------------------------------------------------
# 10. NaN / inf travel no further: window refuses a derived file holding one, evaluate a predictions
# file, load_windows a windows file (one line naming the file and the column)
@pytest.mark.parametrize("col,value", [("x_m", float("nan")), ("speed_mps", float("inf")),
                                       ("heading_rad", float("-inf")), ("lane_offset_m", float("nan")),
                                       ("length_m", float("nan"))])
def test_window_refuses_nan_in_a_derived_file(col, value, stage_artifacts, tmp_path):
    from xtrack.pipeline import io

    df, meta = io.read_parquet(stage_artifacts["derived"])
    if col not in df.columns:
        pytest.skip(f"{col} not in this derived table")
    row = df.height // 3
    bad = df.with_columns(pl.when(pl.int_range(df.height) == row).then(value).otherwise(pl.col(col)).alias(col))
    d = tmp_path / "derived.parquet"
    io.write_parquet(bad, d, meta)
    out = tmp_path / "w.parquet"
    res = runner.invoke(app, ["window", str(d), str(stage_artifacts["scenarios"]), "--out", str(out)])
    assert res.exit_code == 2, res.output
    line = _one_line(res.stderr)
    assert str(d) in line and col in line
    assert not out.exists()


@pytest.mark.parametrize("col,value", [("x_local_m", float("nan")), ("y_local_m", float("inf")),
                                       ("mode_prob", float("nan"))])
def test_evaluate_refuses_nan_in_predictions(col, value, stage_artifacts, tmp_path):
    from xtrack.pipeline import io

    df, meta = io.read_parquet(stage_artifacts["cv"])
    bad = df.with_columns(pl.when(pl.int_range(df.height) == 7).then(value).otherwise(pl.col(col)).alias(col))
    p = tmp_path / "cv.parquet"
    io.write_parquet(bad, p, meta)
    res = runner.invoke(app, ["evaluate", str(p), "--windows", str(stage_artifacts["windows"]), "--out",
                              str(tmp_path / "report")])
    assert res.exit_code == 2, res.output
    line = _one_line(res.stderr)
    assert str(p) in line and col in line
    assert not (tmp_path / "report").exists()


def test_windows_holding_nan_are_refused(stage_artifacts, tmp_path):
    import numpy as np

    from xtrack.pipeline import io, schema

    df, meta = io.read_parquet(stage_artifacts["windows"])
    a = np.array(df[schema.FUT_XY].to_numpy())
    a[2, 5] = np.nan
    bad = df.with_columns(pl.Series(schema.FUT_XY, a, dtype=df.schema[schema.FUT_XY]))
    w = tmp_path / "windows.parquet"
    io.write_parquet(bad, w, meta)
    res = runner.invoke(app, ["predict", "cv", str(w), "--split", "all", "--out", str(tmp_path / "p.parquet")])
    assert res.exit_code == 2 and schema.FUT_XY in _one_line(res.stderr), res.output


# ----------------------------------------------------------------------------------------------------
# 4. SUMO never outlives xtrack: its children die with it even on kill -9, and the next run for the same
# --out removes the dead run's SUMO work folders and spools (tagged with the output)
def _sumo_children(pid: int) -> list:
    import psutil

    out = []
    try:
        for c in psutil.Process(pid).children(recursive=True):
            with contextlib.suppress(psutil.Error):
                if c.name() == "sumo" and "--fcd-output" in c.cmdline():  # a simulation, not `sumo --version`
                    out.append(c)
    except psutil.NoSuchProcess:
        pass
    return out


@pytest.mark.parametrize("args,n_sumo", [(["--minutes", "30", "--frame-rate", "10"], 1),
                                         (["--hours", "0.1", "--minutes", "3", "-j", "2"], 2)],
                         ids=["one_recording", "corpus_2_workers"])
def test_kill_9_of_simulate_kills_sumo_and_the_next_run_cleans_up(args, n_sumo, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import tempfile

    import psutil
    from test_simulate import HAVE_SUMO

    from xtrack.pipeline import io
    from xtrack.pipeline.sim.run import check_out_dir

    if not HAVE_SUMO:
        pytest.skip("SUMO not installed")
    out = tmp_path / "sim"
    proc = subprocess.Popen([sys.executable, "-m", "xtrack.cli.main", "simulate", *args, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sumos: list = []
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None and len(sumos) < n_sumo:
        sumos = _sumo_children(proc.pid)
        time.sleep(0.05)
    assert proc.poll() is None and len(sumos) >= n_sumo, "simulate ended before SUMO could be seen"
    tag = io.temps._target_tag(out)
    left = list(Path(tempfile.gettempdir()).glob(f"xtrack-sim-{tag}-*"))
    assert left, "no tagged SUMO work folder"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    _, alive = psutil.wait_procs(sumos, timeout=5)
    assert not alive, f"{len(alive)} SUMO process(es) outlived simulate"
    assert all(p.exists() for p in left)  # what a kill leaves, until the next run for this output
    check_out_dir(out)  # (what every simulate for --out does first)
    assert not any(p.exists() for p in left)
    assert not list(Path(io.temps._spool_base()).glob(f"xtrack-spool-{tag}-{proc.pid}-*"))
    assert os.path.isdir(out)


def test_pid_reused_by_another_process_does_not_keep_a_stale_temp(tmp_path):
    """A dead owner's pid now held by a process started after the temporary was written: removed."""
    import os

    from xtrack.pipeline import io

    out = tmp_path / "x.parquet"
    stale = tmp_path / f".x.parquet.{os.getppid()}.abcd1234.tmp"  # a live pid (the test runner's parent)...
    stale.write_text("left by a killed run")
    os.utime(stale, (0, 0))  # ... that started long after this file was last written (1970)
    assert io.remove_stale_temps(out) == [stale]
    live = tmp_path / f".x.parquet.{os.getppid()}.efgh5678.tmp"
    live.write_text("being written")
    assert io.remove_stale_temps(out) == [] and live.exists()


# ----------------------------------------------------------------------------------------------------
# 12. Exit 2 leaves nothing written
def test_simulate_rejected_by_sumo_leaves_no_folder(tmp_path, monkeypatch):
    """Whatever SUMO still rejects after the checks (here: a sumo binary that fails), simulate leaves the
    --out folder as it was: none when there was none, the old manifest in an earlier simulate folder."""
    from test_simulate import HAVE_SUMO

    if not HAVE_SUMO:
        pytest.skip("SUMO not installed")
    from xtrack.pipeline.sim import tools

    real = tools.run_tool

    def failing(cmd, t, cwd):
        if Path(cmd[0]).name == "sumo":
            raise InputError("sumo", "SUMO failed: Quitting (on error).")
        return real(cmd, t, cwd)

    monkeypatch.setattr("xtrack.pipeline.sim.run.run_tool", failing)
    out = tmp_path / "sim"
    res = runner.invoke(app, ["simulate", "--minutes", "0.1", "--out", str(out)])
    assert res.exit_code == 2 and "SUMO failed" in _one_line(res.stderr)
    assert not out.exists()
    out.mkdir()
    (out / ".xtrack-manifest.json").write_text('{"stage": "simulate", "files": ["09_tracks.csv"]}')
    before = _tree_bytes(out)
    res = runner.invoke(app, ["simulate", "--minutes", "0.1", "--out", str(out)])
    assert res.exit_code == 2 and _tree_bytes(out) == before


def _tree_bytes(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_simulate_config_on_a_fifo_or_device_is_refused(tmp_path):
    import os

    fifo = tmp_path / "01_simulation.json"
    os.mkfifo(fifo)
    for cfg in (fifo, Path("/dev/zero")):
        t = time.perf_counter()
        res = runner.invoke(app, ["simulate", "--config", str(cfg), "--out", str(tmp_path / "sim")])
        assert res.exit_code == 2, res.output
        assert "regular file" in _one_line(res.stderr) and time.perf_counter() - t < 10
    assert not (tmp_path / "sim").exists()


@pytest.mark.parametrize("folds", ["1000", "40", "9"])
def test_crossval_with_more_folds_than_groups_is_refused_before_any_fold(folds, stage_artifacts, tmp_path):
    wd = tmp_path / "cv"
    res = runner.invoke(app, ["crossval", str(stage_artifacts["derived"]), "--models", "cv", "--folds", folds,
                              "--workdir", str(wd)])
    assert res.exit_code == 2, res.output
    assert "--folds" in _error_line(res.stderr) and "split groups" in _error_line(res.stderr)
    assert not wd.exists()


# ----------------------------------------------------------------------------------------------------
# Also: balance refuses an empty train split and a tracks file given for a derived one; every reader
# refuses zero / negative vehicle sizes (NGSIM included); CommonRoad refuses an unknown version, links to
# missing lanelets and duplicate lanelet ids
@pytest.mark.parametrize("args,needle", [(["--folds", "1000"], "--folds"), (["--folds", "9"], "--folds"),
                                         (["--split", "0:1:1"], "train split is empty")])
def test_balance_refuses_an_empty_split(args, needle, stage_artifacts, tmp_path):
    out = tmp_path / "s.parquet"
    res = runner.invoke(app, ["balance", str(stage_artifacts["derived"]), "--segment-s", "10", *args, "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert needle in _error_line(res.stderr)
    assert not out.exists()


def test_balance_refuses_a_tracks_file(stage_artifacts, tmp_path):
    res = runner.invoke(app, ["balance", str(stage_artifacts["tracks"]), "--out", str(tmp_path / "s.parquet")])
    assert res.exit_code == 2 and "not a derived table" in _one_line(res.stderr), res.output


@pytest.mark.parametrize("col,value", [(5, 0.0), (5, -15.0), (6, 0.0), (6, -6.0)])  # v_Length, v_Width
def test_ngsim_vehicle_sizes_must_be_positive(col, value, tmp_path):
    from test_ingest_ngsim import VEHICLES, write_text

    rows = [list(r) for r in VEHICLES]
    rows[5][col] = value
    _ingest_refused(write_text(tmp_path / "ng.txt", [tuple(r) for r in rows]), "ngsim", tmp_path, "must be > 0")


def _cr_variant(tmp: Path, edit) -> Path:
    text = (DATA / "commonroad" / "USA_US101-8_2_T-1.xml").read_text()
    p = tmp / "USA_US101-8_2_T-1.xml"
    p.write_text(edit(text))
    return p


@pytest.mark.parametrize("edit,needle", [
    (lambda t: t.replace('commonRoadVersion="2018b"', 'commonRoadVersion="2099z"'), "version"),
    (lambda t: t.replace('commonRoadVersion="2018b"', 'commonRoadVersion="2018"'), "version"),
    (lambda t: t.replace('<lanelet id="61">', '<lanelet id="61"><successor ref="999"/>', 1), "not a lanelet"),
    (lambda t: t.replace('ref="61"/>', 'ref="6100"/>', 1), "not a lanelet"),
    (lambda t: t.replace('<lanelet id="29">', '<lanelet id="29"><predecessor ref="5"/>', 1), "not a lanelet"),
    (lambda t: t.replace('<lanelet id="62">', '<lanelet id="61">', 1), "defined twice"),
], ids=["version_2099z", "version_2018", "missing_successor", "missing_adjacent", "missing_predecessor",
        "duplicate_id"])
def test_commonroad_structure_is_checked(edit, needle, tmp_path):
    _ingest_refused(_cr_variant(tmp_path, edit), "commonroad", tmp_path, needle)


@pytest.mark.parametrize("over", [{"minutes": 170.0, "flow_per_lane_veh_h": 4000.0, "lanes": 6, "road_length_m": 20000.0,
                                   "observed_start_m": 300.0, "frame_rate_hz": 25},
                                  {"speed_limit_mps": 1.0, "road_length_m": 20000.0, "minutes": 60.0}])
def test_simulation_work_as_a_whole_is_bounded(over, tmp_path):
    res = runner.invoke(app, ["simulate", "--config", str(_sim_record(tmp_path, **over)), "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and "vehicle-steps" in _one_line(res.stderr), res.output


@pytest.mark.parametrize("args,opt", [
    (["window", "{derived}", "{scenarios}", "--rate-hz", "1e-300"], "--rate-hz"),
    (["derive", "{tracks}", "--window-s", "1e300"], "--window-s"),
    (["balance", "{derived}", "--stride-s", "1e300"], "--stride-s"),
    (["balance", "{derived}", "--segment-s", "1e300"], "--segment-s"),
    (["balance", "{derived}", "--history-s", "1e300", "--segment-s", "1e301"], "--history-s"),
])
def test_huge_durations_and_rates_are_one_line(args, opt, stage_artifacts, tmp_path):
    a = [x.format(**{k: str(v) for k, v in stage_artifacts.items()}) for x in args]
    res = runner.invoke(app, [*a, "--out", str(tmp_path / "o.parquet")])
    assert res.exit_code == 2 and opt in _one_line(res.stderr), res.output


@pytest.mark.parametrize("which,key,value", [("scenarios", "config.history_s", "3"), ("scenarios", "config.future_s", None),
                                             ("windows", "t_fut", "25"), ("windows", "dt_s", float("nan")),
                                             ("windows", "array_shapes", {"hist_traj": ["S", 16]}),
                                             ("windows", "array_shapes", None), ("windows", "dt_s", 1e300),
                                             ("windows", "rate_hz", 0.001), ("cv", "dt_s", 3600.0),
                                             ("cv", "t_fut", -4)])
def test_crafted_stage_metadata_numbers_are_one_line(which, key, value, stage_artifacts, tmp_path):
    import json

    import pyarrow.parquet as pq

    a = {k: str(v) for k, v in stage_artifacts.items()}
    t = pq.read_table(stage_artifacts[which])
    meta = json.loads(pq.read_metadata(stage_artifacts[which]).metadata[b"xtrack"])
    d = meta
    *head, last = key.split(".")
    for k in head:
        d = d[k]
    d[last] = value
    bad = tmp_path / f"{which}.parquet"
    pq.write_table(t.replace_schema_metadata({b"xtrack": json.dumps(meta).encode()}), bad)
    a[which] = str(bad)
    args = {"scenarios": ["window", a["derived"], a["scenarios"], "--out", str(tmp_path / "w.parquet")],
            "windows": ["predict", "cv", a["windows"], "--out", str(tmp_path / "p.parquet")],
            "cv": ["evaluate", a["cv"], "--windows", a["windows"], "--out", str(tmp_path / "r")]}[which]
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    _one_line(res.stderr)


def test_every_numeric_simulation_setting_is_bounded(tmp_path):
    """Property over SimConfig's fields (a field added later included): every number has bounds in
    ``config.BOUNDS``, and a ``--config`` giving any of them a value above, below, NaN, inf, a word or null is
    refused before anything runs, naming the setting."""
    import dataclasses
    import math

    from xtrack.pipeline.sim.config import BOUNDS, SimConfig

    numeric = [f.name for f in dataclasses.fields(SimConfig) if f.type in ("int", "float", int, float)]
    assert sorted(numeric) == sorted(BOUNDS)
    rng = random.Random(27)
    for k, (name, (lo, hi)) in enumerate(sorted(BOUNDS.items())):
        above = hi + max(1, abs(hi)) if isinstance(hi, int) else hi * 10 + 1
        below = lo - max(1, abs(lo)) if isinstance(lo, int) else lo - abs(lo) - 1
        for value in rng.sample([above, below, float("nan"), math.inf, "fast", None], 2):
            d = tmp_path / f"{k}_{value}"
            d.mkdir()
            cfg = _sim_record(d, **{name: value})
            res = runner.invoke(app, ["simulate", "--config", str(cfg), "--out", str(d / "sim")])
            assert res.exit_code == 2, (name, value, res.output)
            assert name in _one_line(res.stderr), (name, value)
            assert not (d / "sim").exists()


@pytest.mark.parametrize("key,value", [("config.history_s", 1e300), ("config.future_s", 1e300),
                                       ("config.history_s", 1e7)])
def test_window_refuses_a_geometry_beyond_memory_before_making_arrays(key, value, stage_artifacts, tmp_path):
    """A scenarios table whose metadata asks for absurd horizons: one line (the memory estimate), no file."""
    import json

    import pyarrow.parquet as pq

    src = stage_artifacts["scenarios"]
    md = dict(pq.read_metadata(src).metadata)
    m = json.loads(md[b"xtrack"])
    m["config"][key.split(".")[1]] = value
    md[b"xtrack"] = json.dumps(m).encode()
    scen = tmp_path / "scenarios.parquet"
    pq.write_table(pq.read_table(src).replace_schema_metadata(md), scen)
    out = tmp_path / "w.parquet"
    res = runner.invoke(app, ["window", str(stage_artifacts["derived"]), str(scen), "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "needs about" in _one_line(res.stderr) and not out.exists()
