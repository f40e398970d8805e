"""REPORT.md's sections beyond the paper's claims C1–C7: the start dependency of the paper's
one-start measure and (d)'s late drops (§7), from the probe files; and the methods beyond the
paper, (f) Profit Sharing only early and (g) reuse judged on the probe, against (b)–(d).

The per-run numbers come from :mod:`dqnrobot.analysis.starts`; here they are reduced across seeds
(the unit, as for the claims: bootstrap CI of the mean over seeds, :mod:`.stats`) and rendered.
Only runs with a probe.csv count in the first two; (f) and (g) are tested by the claims' rules
and margin (:mod:`.claims`) on the probe where every compared run has one. The report passes its
(finished) runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from dqnrobot.analysis import stats
from dqnrobot.analysis.claims import (
    FAR_REWARD,
    REWARD_MARGIN_SHARE,
    SHARE_MARGIN,
    _num_tests,
    _test_max_steps,
    early_window,
    fmt,
    fmt_ci,
    late_window,
    same_runs,
)
from dqnrobot.analysis.results import (
    load_evals,
    load_probe,
    method_label,
    methods_of,
    probe_scores,
    repeated_tests,
    reversal_starts,
)
from dqnrobot.analysis.starts import (
    DROP_SHARE,
    PAPER_DROP_AFTER,
    STARTS_FIGURE,
    drop_windows,
    drops,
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
        seeds: list[int]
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
    methods = methods_of(runs)
    copies = [
        (m, z)
        for i, m in enumerate(methods)
        for z in methods[:i]
        if same_runs(ev, probe, m, z, None)
    ]
    if copies:
        lines += [
            "Rows that are the same runs: "
            + "; ".join(
                f"every {_short(m)} run repeats the {_short(z)} run of its seed row for row "
                "(evals.csv and the probe, the clock aside), so their rows are one measurement"
                for m, z in copies
            )
            + ".",
            "",
        ]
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


def never_escaped(probe: pd.DataFrame) -> tuple[int, ...]:
    """The test starts from which no probe run got away (:func:`.starts.escaped`) at any test."""
    e = probe.assign(escaped=escaped(probe)).groupby("start_index")["escaped"].any()
    return tuple(int(i) for i, v in e.items() if not v)


@dataclass(frozen=True)
class DrawLuck:
    """How the one-start draws fell on some starts, and what that makes of observed − expected
    drops (sums over the seeds' tests in the windows).

    Attributes:
        starts: the starts looked at (those no network got away from).
        hits: draws that fell on them.
        dropped: those of them that were one-start drops.
        draws: all draws (seed × test).
        expected_hits: ``draws`` x their share of the starts: a uniform draw's count.
        gap: observed − expected drops, all starts.
        gap_at: the part of ``gap`` at ``starts`` (drops at draws there minus the share of the
            expected drops they contribute).
    """

    starts: tuple[int, ...]
    hits: int
    dropped: int
    draws: int
    expected_hits: float
    gap: float
    gap_at: float


def draw_luck(
    evals: pd.DataFrame,
    probe: pd.DataFrame,
    starts: tuple[int, ...],
    windows: list[tuple[int, int]],
) -> DrawLuck:
    """:class:`DrawLuck` of the runs in ``evals`` (one method) over the tests in ``windows``.

    Per test, the expected drops are the share of the starts from which that test's network
    would have dropped (:func:`.starts.drop_chance`); the part of it at ``starts`` is their
    count among those over the number of starts, and the observed part at ``starts`` the drops
    at tests that drew one of them. Under uniform, independent draws both parts have mean 0.
    """
    hits = dropped = draws = 0
    gap = gap_at = 0.0
    n_starts = int(probe["start_index"].nunique())
    for seed, ev in evals.groupby("seed"):
        ev = ev.sort_values("test_number")
        tests = ev["test_number"].to_numpy(dtype=int)
        mat = start_matrix(probe, str(ev["method"].iloc[0]), int(seed)).loc[tests]
        r = ev["reward"].to_numpy(dtype=float)
        would = np.zeros(mat.shape, dtype=bool)
        if len(r) > 1:
            best = np.maximum.accumulate(r)[:-1]
            would[1:] = mat.to_numpy(dtype=float)[1:] < DROP_SHARE * best[:, None]
        cols = [list(mat.columns).index(i) for i in starts if i in mat.columns]
        w = np.any([(tests >= a) & (tests <= b) for a, b in windows], axis=0)
        at = np.isin(ev["start_index"].to_numpy(dtype=int), starts)
        observed = drops(r)
        hits += int(at[w].sum())
        dropped += int((observed & at)[w].sum())
        draws += int(w.sum())
        gap += float(observed[w].sum() - would[w].mean(axis=1).sum())
        gap_at += float((observed & at)[w].sum() - would[w][:, cols].sum() / n_starts)
    share = len(starts) / n_starts if n_starts else float("nan")
    return DrawLuck(starts, hits, dropped, draws, draws * share, gap, gap_at)


def _luck_lines(
    evals: pd.DataFrame,
    probe: pd.DataFrame,
    windows: list[tuple[int, int]],
    n: int,
    probe_drops: int,
    tests: int,
) -> list[str]:
    """What the start draws make of observed − expected: the null holds by construction, so a
    CI below 0 is how the draws fell on the starts no network escapes."""
    never = never_escaped(probe)
    if not never:
        return []
    named = " and ".join(
        [", ".join(map(str, never[:-1])), str(never[-1])] if len(never) > 1 else [str(never[0])]
    )
    whole, late = draw_luck(evals, probe, never, [(1, n)]), draw_luck(evals, probe, never, windows)
    wtext = " and ".join(f"{a}–{b}" for a, b in windows)
    seeds = evals["seed"].nunique()
    return [
        "What the verdict rests on: the start of each one-start test is drawn uniformly by a "
        "generator of its own, independent of the network, so observed − expected has mean 0 "
        "by construction and an interval below 0 reports how the draws fell, not fewer drops "
        f"than chance. Starts {named}, from which no {_short(DROP_METHOD)} network got away at "
        f"any test: the draws hit them {whole.hits} times in {whole.draws} (seed × test), "
        f"against {fmt(whole.expected_hits, 1)} with a uniform draw, and {whole.dropped} of "
        f"those {whole.hits} tests were drops. Of observed − expected over tests 1–{n}, "
        f"{fmt(whole.gap, 1)} drops in all "
        f"{seeds} seeds together, {fmt(whole.gap_at, 1)} fall at those starts and "
        f"{fmt(whole.gap - whole.gap_at, 1)} at the others; over tests {wtext}, "
        f"{fmt(late.gap_at, 1)} of {fmt(late.gap, 1)} ({late.hits} of {late.draws} draws "
        f"there, {fmt(late.expected_hits, 1)} expected). The clean finding is the probe's: its "
        "mean "
        f"over the starts that need no reversing dropped in {probe_drops} of the {tests} "
        "tests.",
        "",
    ]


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
        drops = ", ".join(map(str, d.tests[d.probe])) or "none"
        same = int((d.observed == d.reuse_fired).sum())
        lines.append(
            f"- seed {s}: one-start {one} ({int(d.observed[w].sum())} in {wtext}, "
            f"{fmt(float(d.chance[w].sum()), 2)} expected); probe {drops}; best-target reuse "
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
    probe_drops = sum(int(d.probe.sum()) for d in per_run.values())
    tests = sum(len(d.tests) for d in per_run.values())
    ev = evals[evals["seed"].isin(list(per_run))]
    lines += _luck_lines(ev, probe, windows, n, probe_drops, tests)
    return lines


# --- method-f and method-g ---------------------------------------------------------------------

#: The methods beyond the paper this section tests, and those they are compared with.
F, G = "method-f", "method-g"
B, C, D = "method-b", "method-c", "method-d"


class Identities:
    """Which methods' runs repeat which, test by test (:func:`.results.repeated_tests`, from the
    files: evals.csv and the probe, the clock aside), for the section's comparisons.

    Args:
        runs: the analysed runs.
        evals: :func:`.results.load_evals` of them.
        probe: :func:`.results.load_probe` of them, or None.
    """

    def __init__(self, runs: list[Run], evals: pd.DataFrame, probe: pd.DataFrame | None) -> None:
        self.runs, self.evals, self.probe = runs, evals, probe
        self._shared: dict[tuple[str, str], dict[int, int]] = {}

    def shared(self, x: str, y: str) -> dict[int, int]:
        """{seed: first tests the run of ``x`` repeats the ``y`` run of that seed}."""
        if (x, y) not in self._shared:
            self._shared[(x, y)] = repeated_tests(self.evals, self.probe, x, y)
        return self._shared[(x, y)]

    def same(self, x: str, y: str, window: tuple[int, int] | None) -> bool:
        """Whether ``x``'s and ``y``'s runs are the same runs over ``window``
        (:func:`.claims.same_runs`)."""
        return same_runs(self.evals, self.probe, x, y, window)

    def fired(self, method: str) -> dict[int, int]:
        """{seed: best-target reuses} of ``method``'s runs (evals.csv's ``reuse_fired``)."""
        d = self.evals[self.evals["method"] == method]
        return {int(k): int(v) for k, v in d.groupby("seed")["reuse_fired"].sum().items()}

    def config(self, method: str) -> dict[str, Any]:
        """The config of ``method``'s first run."""
        return next((r.config for r in self.runs if r.method == method), {})

    def why(self, x: str, y: str) -> str:
        """Why the runs of ``x`` repeat those of ``y``, from their configs and files."""
        cx, cy = self.config(x), self.config(y)
        keys = sorted(k for k in cx.keys() | cy.keys() if cx.get(k) != cy.get(k))
        diff = " and ".join(f"`{k}` ({cx.get(k)} against {cy.get(k)})" for k in keys)
        text = f"{_short(x)}'s config differs from {_short(y)}'s only in {diff}"
        reuse_keys = {"best_target_reuse", "reuse_measure", "reuse_threshold"}
        if keys == ["ps_until_test"]:
            text += (
                f": Profit Sharing acts as in {_short(y)} until it switches off after test "
                f"{cx.get('ps_until_test')}, so the runs can part only after that test"
            )
        elif set(keys) <= reuse_keys and not any(self.fired(x).values()):
            text += (
                f": best-target reuse never fired in a {_short(x)} run (evals.csv's "
                "`reuse_fired`), and a reuse that never fires changes nothing"
            )
        return text

    def repeats_line(self, x: str, y: str) -> str:
        """Over which first tests each seed's ``x`` run repeats its ``y`` run."""
        shared = self.shared(x, y)
        if len(set(shared.values())) == 1:
            n = next(iter(shared.values()))
            return f"tests 1–{n} (all {len(shared)} seeds)"
        return ", ".join(f"seed {k}: tests 1–{t}" for k, t in shared.items())


def _short(method: str) -> str:
    """``(f)`` for ``method-f``: the letter the section's tables name a method by."""
    return f"({method.removeprefix('method-')})"


def _label(method: str) -> str:
    return method_label(method)


@dataclass(frozen=True)
class Hypothesis:
    """One comparison of the section: X − Y of the mean test reward over ``window``, tested by
    ``kind`` ("superiority": C1–C3's rule, "equivalence": C4's)."""

    text: str
    x: str
    y: str
    window: tuple[int, int] | None
    kind: str


def _by_seed(
    scores: pd.DataFrame, method: str, window: tuple[int, int] | None, column: str = "reward"
) -> dict[int, float]:
    """{seed: mean of ``column`` over the tests in ``window``} of ``method`` (as claims.per_seed,
    with the seeds kept)."""
    d = scores[scores["method"] == method]
    if window is not None:
        d = d[(d["test_number"] >= window[0]) & (d["test_number"] <= window[1])]
    return {int(s): float(v) for s, v in d.groupby("seed")[column].mean().items()}


def _compare(
    scores: pd.DataFrame, h: Hypothesis, margin: float
) -> tuple[stats.Comparison, str, list[int], list[int]]:
    """(comparison, verdict, seeds of X, seeds of Y) of ``h`` on ``scores``, by the claims'
    rules: unpaired over seeds, bootstrap CI of the difference of means, P(X > Y)."""
    x, y = _by_seed(scores, h.x, h.window), _by_seed(scores, h.y, h.window)
    c = stats.compare(list(x.values()), list(y.values()))
    rule = stats.equivalence_verdict if h.kind == "equivalence" else stats.superiority_verdict
    return c, rule(c, margin), sorted(x), sorted(y)


def _window_text(window: tuple[int, int] | None, n: int) -> str:
    return f"1–{n} (all)" if window is None else f"{window[0]}–{window[1]}"


#: A pair of methods over a window -> the claim that compares them, for a row whose X repeats
#: another method's runs: (d) − (c) early is C3, late C4, (c) − (b) over the whole run C2.
Window = tuple[int, int] | None


def _claim_pairs(
    early: tuple[int, int], late: tuple[int, int]
) -> dict[tuple[str, str, Window], str]:
    return {(D, C, early): "C3", (D, C, late): "C4", (C, B, None): "C2"}


def _identity(
    h: Hypothesis, ids: Identities, claims_of: dict[tuple[str, str, Window], str]
) -> tuple[str, str] | None:
    """(verdict cell, reason) where ``h`` compares runs with themselves: X's runs are Y's over
    its tests ("n/a: the same runs over these tests"), or another method's, so the row repeats
    that method's comparison with Y; None where it compares runs that differ."""
    if ids.same(h.x, h.y, h.window):
        return stats.SAME_RUNS, ids.why(h.x, h.y)
    for z in (B, C, D):
        if z in (h.x, h.y) or not ids.same(h.x, z, h.window):
            continue
        claim = claims_of.get((z, h.y, h.window))
        turned = claims_of.get((h.y, z, h.window))
        named = f", {claim}" if claim else f", {turned} with its sign turned" if turned else ""
        return (
            f"n/a: the same runs as {_short(z)} − {_short(h.y)} over these tests{named}",
            ids.why(h.x, z),
        )
    return None


def _hypotheses_table(
    hyps: list[Hypothesis],
    scores: pd.DataFrame,
    evals: pd.DataFrame | None,
    margin: float,
    n: int,
    ids: Identities,
    claims_of: dict[tuple[str, str, Window], str],
) -> list[str]:
    """The rows of one set of hypotheses, then why each row marked n/a is an identity;
    ``evals``: the paper's one-start measure beside the probe's (None where the section rests on
    the one-start measure itself)."""
    lines = [
        "| hypothesis | tests | statistic | rule | estimate | 95 % CI | P(X > Y) | means X; Y "
        "| seeds | verdict | the paper's one-start measure |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    notes: dict[tuple[str, str, Window], list[str]] = {}
    for h in hyps:
        c, verdict, sx, sy = _compare(scores, h, margin)
        identity = _identity(h, ids, claims_of)
        paper = "(the measure itself)"
        if evals is not None:
            p, pv, _, _ = _compare(evals, h, margin)
            pv = "n/a" if identity else pv
            paper = f"{fmt(p.estimate)}, CI {fmt_ci(p.ci)}, P = {fmt(p.p_improvement, 2)} -> {pv}"
        if identity:
            verdict = identity[0]
            notes.setdefault((h.x, identity_base(h, ids), h.window), []).append(f'"{h.text}"')
        rule = "equivalence (C4's)" if h.kind == "equivalence" else "superiority (C1–C3's)"
        lines.append(
            f"| {h.text} | {_window_text(h.window, n)} | {_short(h.x)} − {_short(h.y)} | {rule} | "
            f"{fmt(c.estimate)} | {fmt_ci(c.ci)} | {fmt(c.p_improvement, 2)} | "
            f"{fmt(c.mean_x)}; {fmt(c.mean_y)} | {_seeds(sx)} vs {_seeds(sy)} | **{verdict}** | "
            f"{paper} |"
        )
    if notes:
        lines += [
            "",
            "The rows marked n/a compare runs with themselves: over their tests one side's runs "
            "repeat the other's (or, where the row names another comparison, that method's) row "
            "for row, in evals.csv and the probe, the clock aside. They are true by "
            "construction, not findings:",
            "",
        ]
        for (x, base, window), texts in notes.items():
            lines.append(
                f"- {' and '.join(texts)}, tests {_window_text(window, n)}: every {_short(x)} run "
                f"repeats the {_short(base)} run of its seed over {ids.repeats_line(x, base)}; "
                f"{ids.why(x, base)}."
            )
    return lines


def identity_base(h: Hypothesis, ids: Identities) -> str:
    """The method whose runs ``h``'s X repeats over ``h``'s tests: Y, or another of (b)–(d)."""
    if ids.same(h.x, h.y, h.window):
        return h.y
    return next((z for z in (B, C, D) if z != h.x and ids.same(h.x, z, h.window)), h.y)


def _reuse_lines(evals: pd.DataFrame, n: int, ids: Identities) -> list[str]:
    """Best-target reuses per run (evals.csv's ``reuse_fired``) of (c) and (g), and (c) − (g);
    n/a where (g)'s runs are those of a method without best-target reuse."""
    counts = {
        m: {
            int(s): float(v)
            for s, v in evals[evals["method"] == m].groupby("seed")["reuse_fired"].sum().items()
        }
        for m in (C, G)
    }
    margin = SHARE_MARGIN * n
    lines = [
        "| method | best-target reuses per run, mean [95 % CI] | per seed | seeds |",
        "|---|---|---|---|",
    ]
    for m in (C, G):
        e = Estimate.of(counts[m])
        per = ", ".join(f"{s}: {int(v)}" for s, v in sorted(counts[m].items())) or "none"
        lines.append(f"| {_label(m)} | {e.cell(1)} | {per} | {_seeds(e.seeds)} |")
    c = stats.compare(list(counts[C].values()), list(counts[G].values()))
    verdict = stats.superiority_verdict(c, margin)
    without = [
        z for z in (B,) if not ids.config(z).get("best_target_reuse") and ids.same(G, z, None)
    ]
    if without:
        verdict = (
            f"n/a: the same runs as {_short(without[0])}, which has no best-target reuse, so "
            "(g)'s 0 reuses are (b)'s by construction"
        )
    tests = {len(g) for _, g in evals[evals["method"].isin((C, G))].groupby(["method", "seed"])}
    lines += [
        "",
        f"(g) reuses less often than (c), (c) − (g) reuses per run: {fmt(c.estimate)} "
        f"(95 % CI {fmt_ci(c.ci)}, P = {fmt(c.p_improvement, 2)}, seeds "
        f"{_seeds(sorted(counts[C]))} vs {_seeds(sorted(counts[G]))}; superiority, margin "
        f"{fmt(margin, 0)} reuses = {SHARE_MARGIN:.0%} of the {n} tests as for C5's shares) -> "
        f"**{verdict}**. Tests per run: {', '.join(map(str, sorted(tests))) or 'none'}.",
    ]
    return lines


def lowest_probe_ratios(scores: pd.DataFrame, method: str) -> dict[int, tuple[float, int]]:
    """Per seed of ``method``: the lowest ratio of a test's score to the best score of the tests
    before it (over the tests after a positive best), and the test where it was lowest. On the
    probe's scores of method-g this is what its best-target reuse judged: it fires below
    ``reuse_threshold`` (0.3), so a lowest ratio above it means the rule never fired.

    Args:
        scores: :func:`.results.probe_scores` (or evals) rows of the runs.
        method: the method.
    """
    out = {}
    for seed, g in scores[scores["method"] == method].groupby("seed"):
        g = g.sort_values("test_number")
        r = g["reward"].to_numpy(dtype=float)
        best = np.maximum.accumulate(r)[:-1]
        ok = best > 0
        if len(r) < 2 or not ok.any():
            continue
        ratio = np.where(ok, r[1:] / np.where(ok, best, 1.0), np.inf)
        i = int(np.argmin(ratio))
        out[int(seed)] = (float(ratio[i]), int(g["test_number"].iloc[i + 1]))
    return out


def _never_fired_lines(scores: pd.DataFrame, ids: Identities, on_probe: bool) -> list[str]:
    """Why (g)'s rule did or did not fire, and what a test of probe-judged reuse would need."""
    fired = ids.fired(G)
    threshold = float(ids.config(G).get("reuse_threshold", DROP_SHARE))
    if any(fired.values()):
        per = ", ".join(f"{s}: {v}" for s, v in fired.items())
        return [f"Best-target reuse fired in (g)'s runs (per seed {per}).", ""]
    if not on_probe:
        return ["Best-target reuse never fired in a (g) run.", ""]
    ratios = lowest_probe_ratios(scores, G)
    if not ratios:
        return ["Best-target reuse never fired in a (g) run.", ""]
    lows = [v for v, _ in ratios.values()]
    per = ", ".join(f"seed {s} {fmt(v, 2)} (test {t})" for s, (v, t) in ratios.items())
    needed = np.floor(max(lows) * 100) / 100 + 0.01
    same_b = ids.same(G, B, None)
    lines = [
        f"Best-target reuse fired in none of the {len(fired)} (g) runs. Its rule fires when a "
        f"test's probe mean over the starts that need no reversing falls below "
        f"{threshold:.0%} of the best before it; the lowest ratio of a test's probe mean to "
        f"the best before it was, per seed, {per}: {fmt(min(lows), 2)}–{fmt(max(lows), 2)}, "
        f"never below {fmt(threshold, 2)}."
        + (
            " So every (g) run is the (b) run of its seed, all its tests row for row, and the "
            "rows above that compare (g) compare (b): probe-judged reuse was never tested."
            if same_b
            else ""
        ),
        "",
        "A test of it needs runs in which the rule fires: a `reuse_threshold` of at least "
        f"{fmt(needed, 2)} (above every seed's lowest ratio) makes each run fire at its first "
        "test below the threshold, where it first parts from (b); trained as a method of its "
        "own, its runs against (b) and (c) would then test reuse judged on the probe.",
        "",
    ]
    return lines


def methods_section(runs: list[Run]) -> list[str]:
    """ "Beyond the paper: Profit Sharing only early (method-f) and reuse judged on the probe
    (method-g)" (issue 28, item 2): each against the paper's methods it changes, by the claims'
    rules and margin, on the probe's measure (as C1–C4) with the paper's one-start measure beside.

    Args:
        runs: the report's runs (:func:`.results.analysed_runs`: the finished ones).
    """
    lines = [
        "## Beyond the paper: Profit Sharing only early (method-f) and reuse judged on the probe "
        "(method-g)",
        "",
    ]
    present = set(methods_of(runs))
    if not present & {F, G}:
        return lines + [
            f"No run of {F} or {G} is analysed (the report counts the finished runs): nothing "
            "to compare yet.",
            "",
        ]
    runs = [r for r in runs if r.method in (B, C, D, F, G)]
    evals = load_evals(runs)
    probed = probed_runs(runs)
    on_probe = len(probed) == len(runs)
    probe = load_probe(runs) if on_probe else None
    scores = probe_scores(probe) if probe is not None else evals
    ids = Identities(runs, evals, probe)
    beside = evals if on_probe else None
    measure = (
        "the probe's mean reward per test over the starts that need no reversing (probe.csv), "
        "as C1–C4, with the paper's one-start measure (evals.csv) in the last column"
        if on_probe
        else "the paper's one-start measure (evals.csv): not every run has a probe.csv"
    )
    lines += [
        "Not claims of the paper: (f) is (d) with Profit Sharing switched off after test "
        "`ps_until_test`, the paper's own future work (§6.1.2); (g) is (c) whose best-target "
        "reuse judges a drop on the probe's mean over the starts that need no reversing instead "
        "of the paper's one random start. Each hypothesis is a difference X − Y of the mean test "
        f"reward per run, on {measure}. The rules are the claims': seeds are the unit, unpaired "
        f"as in C1–C4 (percentile bootstrap, {stats.N_RESAMPLES:,} resamples, of the difference "
        "of means; P(X > Y) over seed pairs); superiority (C1–C3's rule): supported if the 95 % "
        f"CI lies above 0 and P(X > Y) >= {stats.MIN_PROB_IMPROVEMENT}, not supported if it lies "
        "below the margin; equivalence (C4's rule): supported if the whole CI lies within ± the "
        "margin, not supported if wholly outside; otherwise, and with fewer than "
        f"{stats.MIN_SEEDS} seeds on a side, inconclusive. The margin is "
        f"{REWARD_MARGIN_SHARE:.0%} of the best possible test reward. Seeds: how many "
        "(which) of each side.",
        "",
    ]
    if F in present:
        n = _num_tests(runs, (C, D, F))
        margin = REWARD_MARGIN_SHARE * FAR_REWARD * _test_max_steps(runs, (C, D, F))
        early, late = early_window(n), late_window(n)
        ps = sorted({int(r.config.get("ps_until_test", 0)) for r in runs if r.method == F})
        hyps = [
            Hypothesis("(f) keeps (d)'s early gain: (f) ≈ (d)", F, D, early, "equivalence"),
            Hypothesis("(f) rises faster than (c), as (d) does (C3)", F, C, early, "superiority"),
            Hypothesis("(f) loses (d)'s late cost: (f) > (d)", F, D, late, "superiority"),
            Hypothesis("(f) performs about like (c) late (C4)", F, C, late, "equivalence"),
            Hypothesis("(f) does better than (c) late", F, C, late, "superiority"),
        ]
        lines += [
            f"### {method_label(F)}",
            "",
            f"Profit Sharing is on up to test {', '.join(map(str, ps))} of {n}. §6.1.2 hopes "
            "that Profit Sharing only early keeps (d)'s early gain and loses its cost later: "
            f"early (C3's tests {early[0]}–{early[1]}) (f) ≈ (d) and (f) > (c); late (C4's tests "
            f"{late[0]}–{late[1]}) (f) > (d), and (f) ≥ (c), which no rule of the claims tests "
            "as such: it holds within the margin where (f) ≈ (c) or (f) > (c) is supported. "
            f"Margin {fmt(margin, 0)}.",
            "",
            *_hypotheses_table(hyps, scores, beside, margin, n, ids, _claim_pairs(early, late)),
            "",
        ]
    else:
        lines += [f"No run of {F} is analysed.", ""]
    if G in present:
        n = _num_tests(runs, (B, C, G))
        margin = REWARD_MARGIN_SHARE * FAR_REWARD * _test_max_steps(runs, (B, C, G))
        hyps = [
            Hypothesis("(g) learns better than (c)", G, C, None, "superiority"),
            Hypothesis("(g) learns better than (b) (C2 for (g))", G, B, None, "superiority"),
        ]
        lines += [
            f"### {_label(G)}",
            "",
            "Over the whole run, does judging the drop on the probe instead of one random start "
            "make best-target reuse pay, and does it stop (c)'s lock-on, reuse firing test "
            f"after test in a run? Margin {fmt(margin, 0)}.",
            "",
            *_hypotheses_table(
                hyps, scores, beside, margin, n, ids, _claim_pairs(early_window(n), late_window(n))
            ),
            "",
            "How often best-target reuse fired (evals.csv's `reuse_fired`, one per test):",
            "",
            *_reuse_lines(evals, n, ids),
            "",
            *_never_fired_lines(scores, ids, on_probe),
        ]
    else:
        lines += [f"No run of {G} is analysed.", ""]
    return lines
