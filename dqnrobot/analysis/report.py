"""results/REPORT.md: the claims C1–C7 of SPEC §3 with their statistics and verdicts, the
sections beyond the paper, figures, the protocol actually run and the config of every method.

The claims are computed in :mod:`dqnrobot.analysis.claims`, the sections beyond the paper in
:mod:`dqnrobot.analysis.beyond`; this module renders them and the runs' protocol as Markdown. It
reads the finished runs only, unless none has finished (:func:`.results.analysed_runs`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dqnrobot.analysis import stats
from dqnrobot.analysis.beyond import drops_section, methods_section, starts_section
from dqnrobot.analysis.claims import MEASURES, evaluate_claims, fmt, fmt_ci
from dqnrobot.analysis.experiment2 import ANALYSED_METHOD, TEST_COURSE
from dqnrobot.analysis.figures import FIGURE_NAMES
from dqnrobot.analysis.results import (
    analysed_runs,
    atomic_write_text,
    load_evals,
    load_probe,
    method_label,
    methods_of,
)
from dqnrobot.analysis.starts import STARTS_FIGURE
from dqnrobot.layout import Run


def _hms(seconds: float) -> str:
    if not np.isfinite(seconds):
        return "n/a"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _protocol_name(run: Run) -> str:
    """The protocol file a run's config.json names; the defaults record none."""
    name = run.meta.get("protocol")
    return str(name) if name else "none (the defaults)"


def _engine(run: Run) -> str:
    """The engine a run's config.json records, with the precision and reason it gives, if any."""
    engine = run.meta.get("engine") or {}
    if not isinstance(engine, dict):
        return str(engine)
    extra = [str(engine[k]) for k in ("precision", "why") if engine.get(k)]
    name = str(engine.get("name") or "not recorded")
    return f"{name} ({': '.join(extra)})" if extra else name


def _protocol_section(runs: list[Run], evals: pd.DataFrame) -> list[str]:
    lines = [
        "## Protocol actually run",
        "",
        "From each run's config.json.",
        "",
        "| method | seeds | finished | protocol | warm-up steps | steps between tests | tests "
        "planned | tests run (min–max) | test step cap | total steps | precision | engine "
        "| version |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in methods_of(runs):
        rs = [r for r in runs if r.method == m]

        def vals(key: str, rs: list[Run] = rs) -> str:
            return ", ".join(sorted({str(r.config.get(key, "?")) for r in rs}))

        counts = evals[evals["method"] == m].groupby("seed")["test"].count()
        run_lo = int(counts.min()) if len(counts) else 0
        run_hi = int(counts.max()) if len(counts) else 0
        total = {
            int(r.config.get("warmup_steps", 0))
            + int(r.config.get("num_tests", 0)) * int(r.config.get("test_interval", 0))
            for r in rs
        }
        lines.append(
            f"| {method_label(m)} | {', '.join(str(r.seed) for r in rs)} | "
            f"{sum(r.done for r in rs)}/{len(rs)} | "
            f"{', '.join(sorted({_protocol_name(r) for r in rs}))} | "
            f"{vals('warmup_steps')} | {vals('test_interval')} | {vals('num_tests')} | "
            f"{run_lo}–{run_hi} | {vals('test_max_steps')} | "
            f"{', '.join(f'{t:,}' for t in sorted(total))} | {vals('precision')} | "
            f"{', '.join(sorted({_engine(r) for r in rs}))} | "
            f"{', '.join(sorted({str(r.meta.get('version', '?')) for r in rs}))} |"
        )
    lines += [
        "",
        "## Wall time",
        "",
        "From the last `wall_time` of each run's evals.csv (seconds since the run started, "
        "resumes included).",
        "",
        "| method | runs | mean per run | shortest | longest | all runs | of which the probe |",
        "|---|---|---|---|---|---|---|",
    ]
    total_all = 0.0
    probe = load_probe(runs)
    for m in methods_of(runs):
        wt = evals[evals["method"] == m].groupby("seed")["wall_time"].max().astype(float)
        if wt.empty:
            lines.append(f"| {method_label(m)} | 0 | n/a | n/a | n/a | n/a | n/a |")
            continue
        total_all += float(wt.sum())
        spent = probe.loc[probe["method"] == m, "seconds"].astype(float).sum()
        share = f"{spent / wt.sum():.1%}" if spent > 0 and wt.sum() > 0 else "n/a"
        lines.append(
            f"| {method_label(m)} | {len(wt)} | {_hms(wt.mean())} | {_hms(wt.min())} | "
            f"{_hms(wt.max())} | {_hms(wt.sum())} | {share} |"
        )
    lines += ["", f"All runs together: {_hms(total_all)} (h:mm:ss).", ""]
    return lines


def _config_section(runs: list[Run]) -> list[str]:
    methods = methods_of(runs)
    first: dict[str, dict[str, Any]] = {}
    for m in methods:
        first[m] = next(r for r in runs if r.method == m).config
    keys = sorted({k for c in first.values() for k in c})
    lines = [
        "## Config of every method",
        "",
        "Keys whose value differs between methods are in bold.",
        "",
        "| key | " + " | ".join(method_label(m) for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for k in keys:
        values = [first[m].get(k, "") for m in methods]
        differs = len({repr(v) for v in values}) > 1
        name = f"**{k}**" if differs else k
        lines.append(f"| {name} | " + " | ".join(str(v) for v in values) + " |")
    lines.append("")
    return lines


def _figures_section(results: Path) -> list[str]:
    captions = {
        "fig6_camera": "Fig. 6: camera images of both mounts",
        "fig8_rewards": "Fig. 8: accumulated reward in each test run (mean, 95 % CI, seeds)",
        "fig9_trajectories": "Fig. 9: trajectories after learning",
        "fig11_generalisation": (
            f"Fig. 11: {method_label(ANALYSED_METHOD)} on the {TEST_COURSE} course"
        ),
        "fig12_state_value": "Fig. 12: state value along a trajectory",
        "fig13_q_values": "Fig. 13: action values in several situations",
    }
    lines = ["## Figures", ""]
    for name in FIGURE_NAMES:
        png = results / "figures" / f"{name}.png"
        if png.is_file():
            lines += [f"![{captions[name]}](figures/{name}.png)", "", f"*{captions[name]}*", ""]
        else:
            lines += [
                f"- {captions[name]}: not drawn (run `dqnrobot plot`; it names the runs it needs)",
                "",
            ]
    return lines


def render_report(results: Path) -> str:
    """The report's markdown text (see :func:`write_report`)."""
    results = Path(results)
    runs = analysed_runs(results)
    evals = load_evals(runs)
    claims = evaluate_claims(results, finished=any(r.done for r in runs))
    versions = sorted({str(r.meta.get("version", "?")) for r in runs})
    lines = [
        "# Replication report: Sasaki, Horiuchi & Kato (2017)",
        "",
        f"Written by `dqnrobot report` (dqnrobot {', '.join(versions)}) from {len(runs)} runs "
        f"under `{results}`. Every number below is computed from the results files.",
        "",
        "## Summary",
        "",
        "| claim | statistic | measure | estimate | 95 % CI | P(X > Y)* | seeds | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in claims:
        digits = 2 if c.key in ("C5", "C6", "C7") else 1
        lines.append(
            f"| {c.key} | {c.statistic} | {c.measure} | {fmt(c.estimate, digits)} | "
            f"{fmt_ci(c.ci, digits)} | {fmt(c.p_improvement, 2)} | {c.seeds} | **{c.verdict}** |"
        )
    lines += [
        "",
        "Seeds are the unit: each statistic is one number per run, CIs are percentile-bootstrap "
        f"intervals ({stats.N_RESAMPLES:,} resamples) of the difference of means over seeds, "
        "P(X > Y) is the share of seed pairs in which the first method wins (ties count one "
        f"half). With fewer than {stats.MIN_SEEDS} seeds on a side a claim is inconclusive. "
        "\\* For C6 and C7, which test one method against a threshold, the column holds the "
        "share of seeds beyond the threshold instead. For C5 the seeds are runs of two methods "
        "pooled.",
        "",
        "Measures: "
        + "; ".join(
            f"**{k}**: {v}" for k, v in MEASURES.items() if k in {c.measure for c in claims}
        )
        + ".",
        "",
        "## Claims in detail",
        "",
    ]
    for c in claims:
        lines += [
            f"### {c.key}: {c.text}",
            "",
            f"- statistic: {c.statistic}",
            f"- measure: {MEASURES[c.measure]}",
            f"- estimate {fmt(c.estimate, 3)}, 95 % CI {fmt_ci(c.ci, 3)}, "
            f"P = {fmt(c.p_improvement, 2)}, seeds {c.seeds}",
            f"- rule: {c.rule}",
        ]
        lines += [f"- {d}" for d in c.details]
        lines += [f"- **verdict: {c.verdict}**", ""]
    lines += starts_section(runs, (results / "figures" / f"{STARTS_FIGURE}.png").is_file())
    lines += drops_section(runs)
    lines += methods_section(runs)
    lines += _figures_section(results)
    lines += _protocol_section(runs, evals)
    lines += _config_section(runs)
    return "\n".join(lines) + "\n"


def write_report(results: Path) -> Path:
    """Write ``results/REPORT.md``: claims C1–C7 with statistics, CIs, verdicts, figures, protocol.

    Args:
        results: the results directory.

    Returns:
        The path of the report.

    Raises:
        DqnRobotError: when ``results`` holds no runs, or a results file is malformed.
    """
    results = Path(results)
    text = render_report(results)
    return atomic_write_text(text, results / "REPORT.md")
