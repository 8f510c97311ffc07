"""Verification reports: confidence intervals, tables, figures, ``report.json`` and ``report.md``.

Every check returns a *section*: a JSON-able dict with ``passed``, ``summary`` (rows for the
PASS/FAIL tables), ``figures`` (PNG names relative to the report directory) and its own
details. This module turns sections into the terminal table, the Markdown report and the JSON
file, so every check (including ones from other modules) renders the same way. Schema:
``docs/report-schema.md``.
"""

from __future__ import annotations

import datetime
import io
import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harness.io import strict_json, write_atomic, write_text_atomic
from harness.machine import cpu_name, versions

#: report.json ``schema`` value; bump when a documented key changes meaning (2: the ``reported``
#: verdict, and the constraints section's bound over initial states instead of steps)
SCHEMA = "harness.verify/2"
#: a verdict (report.json's ``verdict`` key, of the run and of each check) as people read it
VERDICTS = {
    "pass": "PASS",
    "fail": "FAIL",
    "vacuous": "CHECKED NOTHING",
    "reported": "REPORTED, NOT GATED",
    "incomplete": "INCOMPLETE",
}


def pyplot() -> Any:
    """matplotlib on the file-only Agg backend, imported on first use (workers never pay for it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: Path, dpi: int) -> str:
    """Render to memory, then one atomic write (never through a symlink or a half-written PNG)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    pyplot().close(fig)
    write_atomic(Path(path), buffer.getvalue())
    return Path(path).name


def header(**fields: Any) -> dict[str, Any]:
    """Report header: the caller's fields plus versions, date (UTC), CPU and Python."""
    return {
        **fields,
        "versions": versions(),
        "python": platform.python_version(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cpu": cpu_name(),
    }


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "PASS" if value else "FAIL"
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def format_table(rows: Sequence[dict[str, Any]], markdown: bool = False) -> str:
    """Rows of one section as an aligned text table (booleans print as PASS/FAIL)."""
    if not rows:
        return "(no rows)"
    keys = list(dict.fromkeys(k for row in rows for k in row))
    cells = [[_cell(row.get(k)) for k in keys] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        return "\n".join(lines + ["| " + " | ".join(c) + " |" for c in cells])
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    lines = ["  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True))]
    return "\n".join(
        lines + ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    )


def reported_checks(checks: dict[str, Any]) -> list[str]:
    """The checks of a report whose verdict is ``reported`` (reported, not gated)."""
    return [name for name, section in checks.items() if section.get("verdict") == "reported"]


def verify_status(report: Any, planned: Sequence[str] = ()) -> str:
    """A verify report (``report.json`` as read, any shape) in one phrase: ``passed`` only when it is
    complete (``complete`` the JSON true, each of ``planned`` among its checks) and its ``passed``
    and every gated check's are the JSON true; else ``failed: CHECKS``, ``incomplete verify report
    (...)`` or ``damaged verify report (...)``. Whatever a report adds (a gate that checked
    nothing, say), anything short of that full pass is never shown as one. A check reported, not
    gated, is neither: ``passed; reported, not gated: CHECKS`` beside a pass, ``reported, not
    gated: CHECKS (no check was gated)`` when nothing else ran, appended to a failure."""
    checks = report.get("checks") if isinstance(report, dict) else None
    if not isinstance(checks, dict) or not checks or not all(isinstance(v, dict) for v in checks.values()):
        return "damaged verify report (no checks in it)"
    for where, part in (("report", report), *((f"check {k}", v) for k, v in checks.items())):
        if not isinstance(part.get("passed"), bool):
            shown = json.dumps(part.get("passed"), default=repr)[:40]
            return f"damaged verify report ({where}: 'passed' is {shown}, not true or false)"
    if not isinstance(report.get("complete"), bool):
        shown = json.dumps(report.get("complete"), default=repr)[:40]
        return f"damaged verify report ('complete' is {shown}, not true or false)"
    missing = [c for c in planned if c not in checks]
    if not report["complete"] or missing:
        gone = f"; {', '.join(missing)} missing" if missing else ""
        return f"incomplete verify report (only {', '.join(checks)} ran{gone})"
    reported = reported_checks(checks)
    claimed = [k for k in reported if checks[k]["passed"]]
    if claimed:
        return f"damaged verify report ({', '.join(claimed)}: passed, but reported, not gated)"
    failed = [k for k, v in checks.items() if not v["passed"] and k not in reported]
    note = f"reported, not gated: {', '.join(reported)}" if reported else ""
    if report["passed"]:
        if failed:
            return f"damaged verify report (passed, but {', '.join(failed)} failed)"
        if len(reported) == len(checks):
            return "damaged verify report (passed, but no check was gated)"
        return "; ".join(["passed", *([note] if note else [])])
    if len(reported) == len(checks):
        return f"{note} (no check was gated)"
    failures = ", ".join(failed) or "the report is not passed, though no check is marked failed"
    return "; ".join([f"failed: {failures}", *([note] if note else [])])


#: summary columns that name a row: its plant or budget profile, then its c or N
_GROUP_KEYS, _AT_KEYS = ("plant", "profile"), ("c", "N")


def check_verdicts(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Every check of a verify report (its ``report.json`` as a dict) with its verdict, failures
    first, then checks reported, not gated (``verdict`` the text REPORTED, NOT GATED: neither a pass
    nor a failure), then passes, each in run order, and what failed: a report that lists only what
    held hides the run's failures."""
    rows = []
    reported = reported_checks(report["checks"])
    for name, section in report["checks"].items():
        summary = section.get("summary") or []
        failed = [row for row in summary if any(value is False for value in row.values())]
        vacuous = section.get("vacuous")
        what = f"checked nothing: {vacuous}" if vacuous else failures_text(failed) or "-"
        if name in reported:
            what = f"reported, not gated: {section.get('reported')}"
        rows.append(
            {
                "check": name,
                # the JSON true only: "no" is not a pass
                "verdict": VERDICTS["reported"] if name in reported else section.get("passed") is True,
                "failing rows": f"{len(failed)} of {len(summary)}",
                "what failed": what,
            }
        )
    rank = {False: 0, VERDICTS["reported"]: 1, True: 2}
    return sorted(rows, key=lambda row: rank[row["verdict"]])  # stable: run order within each verdict


def failures_text(rows: Sequence[dict[str, Any]]) -> str:
    """Failing summary rows in one line: per plant or profile, each c or N (with the signed
    ``L_policy/L_mpc - 1`` when the row has a ratio) and each false gate with the columns that count
    it (anytime's ``steps k >= fixed c``); a row without naming columns is shown whole."""
    groups: dict[str, list[str]] = {}
    for row in rows:
        group = next((f"{k} {row[k]}" for k in _GROUP_KEYS if k in row), "")
        at = next((f"{k} = {row[k]}" for k in _AT_KEYS if k in row), "")
        items = groups.setdefault(group, [])
        gates = []
        for gate in (k for k, v in row.items() if v is False and k != "passed"):
            counts = [f"{k} {row[k]}" for k in row if gate in k and k != gate]
            gates.append(f"{gate} false" + (f" ({', '.join(counts)})" if counts else ""))
        if isinstance(row.get("ratio"), float):
            first = not any("L_policy/L_mpc - 1" in item for item in items)
            value = f"{'L_policy/L_mpc - 1 = ' if first else ''}{row['ratio'] - 1:+.2%}"
            at = f"{value} at {at}" if at else value
        elif at and not gates:  # the row's first measured number (e_N, a cost gap...)
            measured = next(((k, v) for k, v in row.items() if isinstance(v, float)), None)
            at += f" ({measured[0]} {measured[1]:.4g})" if measured else ""
        if not group and not at and not gates:
            at = ", ".join(f"{k} {_cell(v)}" for k, v in row.items() if k != "passed")
        items.append(" ".join(part for part in (at, ", ".join(gates)) if part))
    return "; ".join(
        f"{group}: {', '.join(items)}" if group else ", ".join(items) for group, items in groups.items()
    )


def plot_series(
    path: Path,
    x: Sequence[float],
    series: Sequence[dict[str, Any]],
    xlabel: str,
    ylabel: str,
    title: str,
    threshold: float | None = None,
    logy: bool = False,
) -> str:
    """Lines with optional CI bands (``{"label", "y", "lo", "hi"}``); returns the file name."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for s in series:
        (line,) = ax.plot(x, s["y"], marker="o", ms=3, label=s["label"])
        if s.get("lo") is not None:
            ax.fill_between(x, s["lo"], s["hi"], color=line.get_color(), alpha=0.25, lw=0)
    if threshold is not None:
        ax.axhline(threshold, color="k", ls="--", lw=1, label=f"threshold {threshold:g}")
    if logy:  # symlog: exact policies score 0 or ~1e-16, which a log axis cannot show
        ax.set_yscale("symlog", linthresh=1e-6)
        values = np.concatenate(
            [np.asarray(s["lo" if s.get("lo") is not None else "y"], float) for s in series]
        )
        if np.all(values[np.isfinite(values)] >= 0):
            ax.set_ylim(bottom=0)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, 110)


def plot_tracking(path: Path, t: np.ndarray, ref: np.ndarray, runs: dict[int, dict[str, np.ndarray]]) -> str:
    """Tracking (y vs r) and control per cycle count ``c``: policy against exact MPC.

    ``runs[c]`` holds ``y_policy``, ``y_mpc`` (T+1,) and ``u_policy``, ``u_mpc`` (T,).
    """
    plt = pyplot()
    cs = sorted(runs)
    fig, axes = plt.subplots(2, len(cs), figsize=(3.2 * len(cs), 5), squeeze=False, sharex=True)
    for j, c in enumerate(cs):
        run = runs[c]
        ax = axes[0, j]
        ax.plot(t, ref, "k--", lw=1, label="r")
        ax.plot(t, run["y_mpc"], lw=1.5, label="MPC")
        ax.plot(t, run["y_policy"], lw=1, label="policy")
        ax.set_title(f"c = {c}")
        ax.set_ylabel("y [m]" if j == 0 else "")
        axes[1, j].step(t[:-1], run["u_mpc"], where="post", lw=1.5, label="MPC")
        axes[1, j].step(t[:-1], run["u_policy"], where="post", lw=1, label="policy")
        axes[1, j].set_xlabel("t [s]")
        axes[1, j].set_ylabel("u" if j == 0 else "")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, 100)


def _verdict(part: dict[str, Any]) -> str:
    """A report's or a section's verdict as people read it (older reports have ``passed`` only)."""
    return VERDICTS.get(part.get("verdict"), "PASS" if part.get("passed") is True else "FAIL")


def render_markdown(report: dict[str, Any]) -> str:
    """The human-readable report: header, then one section per check with its table and figures."""
    head = report["header"]
    reported = reported_checks(report["checks"])
    lines = [
        f"# Verification report: {_verdict(report)}",
        "",
        *([f"- reported, not gated (not a pass, not a failure): {', '.join(reported)}"] if reported else []),
        f"- policy: `{head.get('policy')}`",
        f"- dataset: `{head.get('dataset')}` (hash `{head.get('dataset_hash')}`)",
        f"- problem: `{json.dumps(head.get('problem'))}`",
        f"- versions: {', '.join(f'{k} {v}' for k, v in head['versions'].items())}; python {head['python']}",
        f"- date: {head['date']}; CPU: {head['cpu']}",
        f"- command options: `{json.dumps(report.get('options', {}))}`",
        "",
    ]
    for name, section in report["checks"].items():
        lines += [f"## {name}: {_verdict(section)}", ""]
        if section.get("vacuous"):
            lines += [f"**Checked nothing** (not a pass): {section['vacuous']}.", ""]
        if name in reported:
            lines += [f"**Reported, not gated** (not a pass, not a failure): {section.get('reported')}.", ""]
        if section.get("description"):
            lines += [section["description"], ""]
        lines += [format_table(section["summary"], markdown=True), ""]
        lines += [f"![{name}]({fig})" for fig in section.get("figures", [])]
        lines.append("")
    return "\n".join(lines)


def write_report(report: dict[str, Any], out: Path) -> tuple[Path, Path]:
    """Write ``report.json`` and ``report.md`` under ``out`` (figures are already there)."""
    out.mkdir(parents=True, exist_ok=True)
    text = strict_json(report, indent=2)
    json_path, md_path = out / "report.json", out / "report.md"
    write_text_atomic(json_path, text + "\n")
    write_text_atomic(md_path, render_markdown(json.loads(text)))
    return json_path, md_path
