"""The report artifact of ``evaluate``: its writer, its reader and its output check, and its Markdown.

The report dict ``compute`` returns (``pipeline.evaluate``) is written into a report directory
(:func:`write_report`) as ``metrics.json`` (the dict, floats rounded to 1e-6) and ``metrics.md`` (one table
per ``model.metric_registry.TABLES`` entry, the bootstrap intervals (table D), the spread over seeds (table F) and,
under the literature's protocol, table L first: :func:`render_markdown`), with the figures of
``pipeline.plots``; :func:`read_report` reads ``metrics.json`` back (the docs scripts)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from xtrack.model.metric_registry import METRICS, TABLES
from xtrack.pipeline import io, schema

METRICS_JSON = "metrics.json"
METRICS_MD = "metrics.md"
PLOT = "rmse_vs_horizon.png"
STAGE = "evaluate"
RELIABILITY_PLOT = "reliability.png"
#: the files evaluate writes into its report directory (besides ``io.MANIFEST``); the reliability plot only
#: for models that give probabilities
REPORT_FILES = (METRICS_JSON, METRICS_MD, PLOT, RELIABILITY_PLOT)

#: the model every other is compared with (paired bootstrap differences)
BASELINE_REFERENCE = "cv"
#: marks a model whose training the wall-clock cap ended, in every table of metrics.md
TIME_CAP_MARK = " (time-capped)"


def _fmt(v, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def md_table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table: the header row, its separator, one line per row (cells already formatted)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def get_path(d: dict, key: tuple[str, ...]):
    for k in key:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _ci(v) -> str:
    return "-" if not v or any(x is None for x in v) else f"[{v[0]:.3f}, {v[1]:.3f}]"


#: published NGSIM figures (US-101 + I-80, the standard test split of preprocess_data.m), RMSE in m at 1..5 s,
#: quoted under table L as a reference for the CV sanity line; not computed here and not on these data
PUBLISHED_NGSIM_RMSE_M = {
    "cv (as re-listed by later papers)": (0.59, 1.59, 2.87, 4.44, 6.25),
    "CS-LSTM (Deo & Trivedi 2018)": (0.61, 1.27, 2.08, 3.10, 4.37),
}


def render_literature(report: dict) -> str:
    """Table L: the literature's protocol (module docstring), one row per model, CV first."""
    ms = sorted(report["models"], key=lambda r: r["model"] != BASELINE_REFERENCE)
    hs = report["horizons_s"]
    nll = any(get_path(r, ("nll_at", f"{h}s")) is not None for r in ms for h in hs)
    head = ["Model", *[f"RMSE {h} s" for h in hs]] + ([f"NLL {h} s" for h in hs] if nll else [])
    rows = []
    for r in ms:
        row = [r["model"], *[_fmt(get_path(r, ("rmse", f"{h}s")), 2) for h in hs]]
        if nll:
            row += [_fmt(get_path(r, ("nll_at", f"{h}s")), 2) for h in hs]
        rows.append(row)
    n = ms[0].get("n_at", {}) if ms else {}
    counts = ", ".join(f"{h} s: {n[f'{h}s']}" for h in hs if f"{h}s" in n)
    ref = "; ".join(f"{k} {' / '.join(f'{v:.2f}' for v in vals)}" for k, vals in PUBLISHED_NGSIM_RMSE_M.items())
    title = ("## Table L: the literature's protocol (CS-LSTM / NGSIM): RMSE (m) over every sample, missing "
             "future steps masked")
    note = (f"Samples counted per horizon ({ms[0]['model'] if ms else '-'}): {counts or '-'}. NLL: nats of the "
            f"position at that horizon (metres; models with scales). For reference, published on NGSIM (not "
            f"these data): {ref}.")
    tail = ("Tables below: the same windows, missing steps left out; the paper's own tables come from its "
            "balanced windows (`xtrack balance` without --protocol).")
    return f"{title}\n\n{md_table(head, rows)}\n\n{note}\n\n{tail}\n"


def render_markdown(report: dict) -> str:
    """The paper's tables, one per ``model.metric_registry.TABLES`` entry, built from the metric registry, and the
    bootstrap intervals (table D) of the metrics that have them; under the cslstm protocol table L first."""
    from xtrack.pipeline.train_config import time_cap_text

    capped = [m for m in report["models"] if m.get("time_cap")]
    ms = [dict(m, model=m["model"] + TIME_CAP_MARK) if m.get("time_cap") else m for m in report["models"]]
    names = [m["model"] for m in ms]
    literature = report.get("protocol") == schema.PROTOCOL_CSLSTM
    parts = [render_literature(report)] if literature else []
    for tkey, (title, layout) in TABLES.items():
        if tkey == "L":  # rendered by render_literature
            continue
        mets = [m for m in METRICS if m.table == tkey and any(get_path(r, m.key) is not None for r in ms)]
        if not mets:
            continue
        if layout == "horizons":
            head, rows = ["Horizon (s)", *names], [[m.label, *[_fmt(get_path(r, m.key)) for r in ms]] for m in mets]
        elif layout == "maneuvers":
            head = ["Model"]
            for m in mets:
                head += [m.label] + [f"{m.label} {man}" for man in schema.MANEUVERS if m.per_maneuver]
            rows = []
            for r in ms:
                row = [r["model"]]
                for m in mets:
                    row.append(_fmt(get_path(r, m.key)))
                    if m.per_maneuver:
                        row += [_fmt(get_path(r["per_maneuver"][man], m.key)) for man in schema.MANEUVERS]
                rows.append(row)
        else:
            head = ["Model", "windows", *[m.label for m in mets]]
            rows = [[r["model"], str(r["n_windows"]), *[_fmt(get_path(r, m.key), m.digits) for m in mets]] for r in ms]
        parts.append(f"## Table {tkey}: {title}\n\n{md_table(head, rows)}\n")
    ivl = [m for m in METRICS if m.interval]
    bs = report.get("bootstrap", {})
    if ivl and any(r.get("intervals") for r in ms):
        head = ["Model"] + [f"{m.name} 95% CI" for m in ivl]
        ref = bs.get("reference", BASELINE_REFERENCE)
        head += [f"{m.name} - {ref} [95% CI]" for m in ivl]
        rows = []
        for r in ms:
            row = [r["model"], *[_ci(r.get("intervals", {}).get(m.name)) for m in ivl]]
            for m in ivl:
                d = r.get("vs_cv", {}).get(m.name)
                row.append("-" if d is None or d["diff"] is None else f"{d['diff']:+.3f} {_ci(d['ci'])}")
            rows.append(row)
        parts.append(f"## Table D: 95 % bootstrap intervals ({bs.get('samples')} resamples of the windows, seed "
                     f"{bs.get('seed')}) and paired differences to {ref} on the same windows\n\n"
                     f"{md_table(head, rows)}\n")
    spread = report.get("seed_spread") or {}
    if spread:
        head = ["Model", "seeds"] + [f"{m.name} mean ± std (min - max)" for m in ivl]
        rows = []
        for base, e in spread.items():
            cells = [base, ",".join(str(s) for s in e["seeds"])]
            for m in ivl:
                d = e.get(m.name)
                cells.append("-" if not d else f"{d['mean']:.3f} ± {d['std']:.3f} ({d['min']:.3f} - {d['max']:.3f})")
            rows.append(cells)
        parts.append(f"## Table F: spread over training seeds (each seed scored on the same windows)\n\n"
                     f"{md_table(head, rows)}\n")
    note = "" if report["same_window_set"] else "\n**Warning:** models were evaluated on different window sets.\n"
    note += "".join(f"\n**Warning:** {m['model']}{TIME_CAP_MARK}: {time_cap_text(m['time_cap'])}.\n" for m in capped)
    return f"# Evaluation on {report['windows']['file']}\n{note}\n" + "\n".join(parts)


def check_report_output(out: str | Path, inputs=()) -> Path:
    """``io.check_output`` for a report directory at ``out``: absent, empty or an earlier report (its
    ``io.MANIFEST`` says so); only :data:`REPORT_FILES` are ever replaced in it."""
    return io.check_output(out, STAGE, "report directory", kind="dir", files=REPORT_FILES, inputs=inputs)


def write_report(report: dict, out: Path) -> str:
    """Write the (rounded) ``report`` into the directory ``out`` (checked with :func:`check_report_output`):
    metrics.json, metrics.md and the figures, each atomically; the reliability diagram only when some model
    gives probabilities (else an earlier report's is removed). Returns the Markdown."""
    from xtrack.pipeline.plots import plot_reliability, plot_rmse

    md = render_markdown(report)
    with io.manifest_first(out, STAGE, REPORT_FILES):  # a failure before the first file: no folder left
        with io.atomic_path(out / METRICS_JSON) as tmp:
            tmp.write_text(json.dumps(report, indent=2) + "\n")
        with io.atomic_path(out / METRICS_MD) as tmp:
            tmp.write_text(md)
        with io.atomic_path(out / PLOT) as tmp:
            plot_rmse(report, tmp)
        if any(m.get("reliability") for m in report["models"]):
            with io.atomic_path(out / RELIABILITY_PLOT) as tmp:
                plot_reliability(report, tmp)
        else:  # no model gives probabilities: an earlier report's diagram (ours, per the manifest) is stale
            (out / RELIABILITY_PLOT).unlink(missing_ok=True)
    return md


def read_report(path: str | Path) -> dict:
    """The report dict of a ``metrics.json`` (``report/metrics.json`` of evaluate, run or crossval)."""
    return json.loads(Path(path).read_text())
