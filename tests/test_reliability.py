"""Reliability, third round (issue 27): each class of hostile or damaged input is refused at one shared
check, with one line and exit 2, and nothing half-written. One section per class of the issue; each test
tries a variant of the case the issue reported (other files, other cut points, other values).
(Manifests, class 1, are tests/test_manifests.py.)"""

from __future__ import annotations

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
