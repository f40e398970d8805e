"""REPORT.md's sections beyond the paper's claims C1–C7: the start dependency of the paper's
one-start measure and (d)'s late drops (§7), from the probe files.

The per-run numbers come from :mod:`dqnrobot.analysis.starts`; here they are reduced across seeds
(the unit, as for the claims: bootstrap CI of the mean over seeds, :mod:`.stats`) and rendered.
Only runs with a probe.csv count; the report passes its (finished) runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dqnrobot.analysis import stats
from dqnrobot.analysis.claims import fmt, fmt_ci
from dqnrobot.analysis.results import (
    load_evals,
    load_probe,
    method_label,
    methods_of,
    probe_scores,
    reversal_starts,
)
from dqnrobot.analysis.starts import (
    DROP_SHARE,
    PAPER_DROP_AFTER,
    STARTS_FIGURE,
    drop_windows,
    escaped,
    run_drops,
    start_matrix,
    variance_shares,
)
from dqnrobot.layout import PROBE_CSV, Run
from dqnrobot.world.reversal import SURVIVAL_HORIZON

#: The method whose late drops the paper describes (§7).
DROP_METHOD = "method-d"


@dataclass(frozen=True)
class Estimate:
    """The mean over seeds of a per-seed statistic, its bootstrap CI, and the seeds."""

    estimate: float
    ci: tuple[float, float]
    seeds: list[int]

    @classmethod
    def of(cls, values: dict[int, float]) -> Estimate:
        """From {seed: value}; non-finite values are left out."""
        ok = {s: v for s, v in sorted(values.items()) if np.isfinite(v)}
        a = np.array(list(ok.values()), dtype=float)
        mean = float(a.mean()) if len(a) else float("nan")
        return cls(mean, stats.bootstrap_mean_ci(a), list(ok))

    def cell(self, digits: int = 2) -> str:
        """``estimate [low, high]`` as the report prints it."""
        return f"{fmt(self.estimate, digits)} {fmt_ci(self.ci, digits)}"


def _seeds(seeds: list[int]) -> str:
    return f"{len(seeds)} ({', '.join(map(str, seeds))})" if seeds else "0"


def probed_runs(runs: list[Run]) -> list[Run]:
    """The runs with a probe.csv."""
    return [r for r in runs if r.file(PROBE_CSV).is_file()]


def _track(runs: list[Run]) -> str:
    tracks = {str(r.config.get("track", "figure8")) for r in runs}
    return sorted(tracks)[0] if len(tracks) == 1 else "figure8"


# --- the start dependency ----------------------------------------------------------------------


def _shares_table(probe: pd.DataFrame, runs: list[Run], rev: tuple[int, ...]) -> list[str]:
    lines = [
        "| method | starts | start share | network (test) share | rest | start − network "
        "| seeds | verdict: the start explains more than the network |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in methods_of(runs):
        seeds = sorted(r.seed for r in runs if r.method == m)
        n = probe["start_index"].nunique()
        for label, keep in ((f"all {n}", None), (f"{n - len(rev)} (no reversing)", rev)):
            start, test, rest, gap = {}, {}, {}, {}
            for s in seeds:
                mat = start_matrix(probe, m, s)
                if keep is not None:
                    mat = mat.drop(columns=[c for c in keep if c in mat.columns])
                v = variance_shares(mat.to_numpy(dtype=float))
                start[s], test[s], rest[s], gap[s] = v.start, v.test, v.rest, v.start - v.test
            g = Estimate.of(gap)
            vals = np.array([gap[s] for s in g.seeds])
            lines.append(
                f"| {method_label(m)} | {label} | {Estimate.of(start).cell()} | "
                f"{Estimate.of(test).cell()} | {Estimate.of(rest).cell()} | {g.cell()} | "
                f"{_seeds(g.seeds)} | {stats.threshold_verdict(vals, 0.0)} |"
            )
    return lines


def _escape_table(probe: pd.DataFrame, runs: list[Run], rev: tuple[int, ...]) -> list[str]:
    probe = probe.assign(escaped=escaped(probe))
    lines = [
        "| method | " + " | ".join(f"start {i}" for i in rev) + " | seeds |",
        "|---|" + "---|" * len(rev) + "---|",
    ]
    for m in methods_of(runs):
        d = probe[probe["method"] == m]
        cells, seeds = [], []
        for i in rev:
            e = Estimate.of(d[d["start_index"] == i].groupby("seed")["escaped"].mean().to_dict())
            cells.append(e.cell())
            seeds = e.seeds or seeds
        lines.append(f"| {method_label(m)} | {' | '.join(cells)} | {_seeds(seeds)} |")
    return lines


def starts_section(runs: list[Run], figure: bool) -> list[str]:
    """ "Beyond the paper: the start against the network" (issue 28, item 3).

    Args:
        runs: the report's runs; those with a probe.csv count.
        figure: whether the figure was drawn (``figures/STARTS_FIGURE.png``).
    """
    runs = probed_runs(runs)
    lines = ["## Beyond the paper: the start against the network", ""]
    if not runs:
        return lines + ["No run has a probe.csv: nothing to decompose.", ""]
    probe = load_probe(runs)
    rev = reversal_starts(_track(runs))
    n = probe["start_index"].nunique()
    lines += [
        "Not one of the paper's claims. The paper scores each test by one greedy run from a "
        "random test start (evals.csv); the probe drives the same network from every one of the "
        f"{n} starts, and the one-start reward of a test is that run's probe reward at the drawn "
        "start. Per seed, the probe's tests × starts rewards are split into a start effect, a "
        "test (network) effect and the rest (two-way sums of squares); with a uniform start draw "
        "the start's share is the share of the one-start reward's variance the start explains. "
        "Mean over seeds, 95 % bootstrap CI over seeds; verdict: supported if the CI of start − "
        "network lies above 0, not supported if below, otherwise inconclusive (with fewer than "
        f"{stats.MIN_SEEDS} seeds inconclusive). Starts {', '.join(map(str, rev))} are those "
        "only reversing survives (`starts_needing_reversal`); the second row of each method "
        "leaves them out.",
        "",
        *_shares_table(probe, runs, rev),
        "",
        f"How often a network got away from the starts only reversing survives (drove more "
        f"than {SURVIVAL_HORIZON} actions), share of the tests, mean over seeds [95 % CI]:",
        "",
        *_escape_table(probe, runs, rev),
        "",
    ]
    ev = load_evals(runs)
    if not ev.empty:
        per_seed = ev.pivot_table(
            index=["seed", "test_number"], columns="method", values="start_index"
        )
        if per_seed.shape[1] > 1 and bool((per_seed.nunique(axis=1) == 1).all()):
            lines += [
                "Every method's runs of one seed drew the same starts, test by test: the "
                "one-start comparisons between methods are paired on the start draws.",
                "",
            ]
        # Count each (seed, test) draw once: where the methods share the draws, the runs of a
        # seed are not independent draws of the start
        draws = ev.drop_duplicates(["seed", "test_number"])
        drawn = draws["start_index"].astype(int).value_counts()
        lines += [
            "The one-start test runs drew "
            + ", ".join(f"start {i} {int(drawn.get(i, 0))} times" for i in rev)
            + f" in {len(draws):,} draws (seed × test; {fmt(len(draws) / n, 1)} each with a "
            f"uniform draw over {n}).",
            "",
        ]
    if figure:
        caption = "Beyond the paper: probe reward by start and test (mean over seeds)"
        lines += [f"![{caption}](figures/{STARTS_FIGURE}.png)", "", f"*{caption}*", ""]
    return lines


# --- (d)'s late drops --------------------------------------------------------------------------


def drops_section(runs: list[Run]) -> list[str]:
    """ "Beyond the paper: (d)'s late drops" (issue 28, item 4): drops after tests 30 and 45 on
    the one-start measure and on the probe, against what the start draws predict."""
    lines = [f"## Beyond the paper: {method_label(DROP_METHOD)[:3]}'s late drops (§7)", ""]
    runs = [r for r in probed_runs(runs) if r.method == DROP_METHOD]
    if not runs:
        return lines + [f"No {DROP_METHOD} run has a probe.csv.", ""]
    evals, probe = load_evals(runs), load_probe(runs)
    scores = probe_scores(probe)
    per_run = {}
    for r in runs:
        ev = evals[evals["seed"] == r.seed]
        d = None if ev.empty else run_drops(ev, probe, scores[scores["seed"] == r.seed])
        if d is not None:
            per_run[r.seed] = d
    if not per_run:
        return lines + ["No run has both evals.csv and a probe of every test.", ""]
    planned = {int(r.config.get("num_tests", 0)) for r in runs if r.seed in per_run} - {0}
    n = min(planned) if planned else max(int(d.tests.max()) for d in per_run.values())
    windows = drop_windows(n)
    wtext = " and ".join(f"{a}–{b}" for a, b in windows)
    lines += [
        f"Not one of the paper's claims: its §7 names \"the decrease in the accumulated reward "
        f'after {PAPER_DROP_AFTER[0]} and {PAPER_DROP_AFTER[1]} tests in method (d)". A drop is '
        f"a test whose reward falls below {DROP_SHARE:.0%} of the run's best so far (the rule "
        "of best-target reuse), on the paper's one-start measure (evals.csv) and on the probe's "
        "mean over the starts that need no reversing. The start draws alone predict, per test, "
        "the share of the test starts from which that test's network would have scored a drop "
        "(its probe rewards against the one-start best so far); the sum over tests is the "
        "expected number of drops, and observed − expected has mean 0 when only the draws make "
        "them. Per seed counts, mean over seeds [95 % bootstrap CI]; verdict on observed − "
        "expected by the rule of C6/C7: supported if the CI lies above 0, not supported if "
        "below, otherwise inconclusive.",
        "",
        "| tests | one-start drops | expected from the start draws | observed − expected | "
        "probe drops | seeds | verdict: more drops than the draws predict |",
        "|---|---|---|---|---|---|---|",
    ]
    spans = [(f"{wtext} (after {PAPER_DROP_AFTER[0]} and {PAPER_DROP_AFTER[1]})", windows)]
    spans.append((f"all 1–{n}", [(1, n)]))
    for label, ws in spans:
        obs, exp, gap, prb = {}, {}, {}, {}
        for s, d in per_run.items():
            w = d.in_windows(ws)
            obs[s], exp[s] = float(d.observed[w].sum()), float(d.chance[w].sum())
            gap[s], prb[s] = obs[s] - exp[s], float(d.probe[w].sum())
        g = Estimate.of(gap)
        verdict = stats.threshold_verdict(np.array([gap[s] for s in g.seeds]), 0.0)
        lines.append(
            f"| {label} | {Estimate.of(obs).cell()} | {Estimate.of(exp).cell()} | "
            f"{g.cell()} | {Estimate.of(prb).cell()} | {_seeds(g.seeds)} | {verdict} |"
        )
    lines += ["", "Per seed, the tests that dropped:", ""]
    for s, d in per_run.items():
        w = d.in_windows(windows)
        one = ", ".join(map(str, d.tests[d.observed])) or "none"
        prb = ", ".join(map(str, d.tests[d.probe])) or "none"
        same = int((d.observed == d.reuse_fired).sum())
        lines.append(
            f"- seed {s}: one-start {one} ({int(d.observed[w].sum())} in {wtext}, "
            f"{fmt(float(d.chance[w].sum()), 2)} expected); probe {prb}; best-target reuse "
            f"fired at exactly these one-start drops in {same} of {len(d.tests)} tests"
        )
    in_w = [d.in_windows(windows) for d in per_run.values()]
    parts = []
    for name, hits in (
        ("one-start measure", [d.observed[w] for d, w in zip(per_run.values(), in_w, strict=True)]),
        ("probe", [d.probe[w] for d, w in zip(per_run.values(), in_w, strict=True)]),
    ):
        total, seeds = sum(int(h.sum()) for h in hits), sum(bool(h.any()) for h in hits)
        parts.append(f"{name} {total} (in {seeds} of {len(hits)} seeds)")
    lines += ["", f"Drops in tests {wtext}: {'; '.join(parts)}.", ""]
    return lines
