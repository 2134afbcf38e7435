"""The fleet's report: ``OUT/fleet.csv`` (for scripts and spreadsheets) and ``OUT/fleet.html`` (for a person),
one row per log: status, reason, keyframes, poses, rejections, the ATE when a ground truth was given, wall time.

A skipped log shows the figures of the run in its folder (the ledger kept them) and the wall time of the
check that skipped it; ``run wall s`` is the time the run itself took when it was made.
"""

from __future__ import annotations

import csv
import html
from pathlib import Path
from typing import Any, Iterable, Sequence

__all__ = ["COLUMNS", "status_counts", "write_reports"]

COLUMNS = ("name", "log", "status", "reason", "keyframes", "poses", "rejections", "ate_se3_rmse_m",
           "ate_absolute_rmse_m", "wall_s", "run_wall_s", "out")
_NUMERIC = frozenset(("keyframes", "poses", "rejections", "ate_se3_rmse_m", "ate_absolute_rmse_m", "wall_s",
                      "run_wall_s"))  # right-aligned in the HTML table


def status_counts(entries: Iterable[dict[str, Any]]) -> dict[str, int]:
    """How many entries are ``ok``, ``skipped`` and ``failed``."""
    n = {"ok": 0, "skipped": 0, "failed": 0}
    for e in entries:
        n[e["status"]] += 1
    return n


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def _write_csv(path: Path, entries: Sequence[dict[str, Any]]) -> None:
    from ..io.atomic import atomic_output

    with atomic_output(path, "w") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(COLUMNS)
        for e in entries:
            w.writerow([_cell(e.get(c)) for c in COLUMNS])


_STYLE = ("body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}"
          "td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;vertical-align:top}"
          "td.num{text-align:right}.ok{background:#e6f4e6}.skipped{background:#eef}.failed{background:#fbe4e4}")


def _write_html(path: Path, entries: Sequence[dict[str, Any]], meta: dict[str, Any]) -> None:
    from ..io.atomic import atomic_output

    n = status_counts(entries)
    head = "".join(f"<th>{html.escape(c)}</th>" for c in COLUMNS)
    rows = []
    for e in entries:
        cells = []
        for c in COLUMNS:
            text = html.escape(_cell(e.get(c)))
            if c == "name" and e["status"] in ("ok", "skipped"):
                text = f'<a href="{html.escape(e["name"])}/report.html">{text}</a>'
            cells.append(f'<td class="num">{text}</td>' if c in _NUMERIC else f"<td>{text}</td>")
        rows.append(f'<tr class="{html.escape(e["status"])}">{"".join(cells)}</tr>')
    body = (f"<h1>graphloc optimise-many: {len(entries)} logs</h1>"
            f"<p>{n['ok']} run, {n['skipped']} skipped (same inputs as the run in their folder), {n['failed']} failed; "
            f"wall {meta.get('wall_s', 0.0):.1f} s (Ray start {meta.get('ray_init_s', 0.0):.1f} s, "
            f"{html.escape(str(meta.get('address')))}, {meta.get('cpus_per_log')} CPU per log)</p>"
            f"<table><tr>{head}</tr>{''.join(rows)}</table>")
    with atomic_output(path, "w") as fh:
        fh.write(f"<!doctype html><html><head><meta charset='utf-8'><title>fleet</title><style>{_STYLE}</style>"
                 f"</head><body>{body}</body></html>\n")


def write_reports(out: Path, entries: Sequence[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Path]:
    """Both files into ``out`` (each written whole, atomically); their paths."""
    files = {"csv": Path(out) / "fleet.csv", "html": Path(out) / "fleet.html"}
    _write_csv(files["csv"], entries)
    _write_html(files["html"], entries, meta)
    return files
