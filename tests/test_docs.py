"""The docs cannot go stale silently (issue 26).

- The README's verdict table is the summary of ``results/paper/REPORT.md`` (which ``dqnrobot
  report`` writes and ``tests/test_published_results.py`` regenerates), row by row, rounded as
  the README prints it.
- Every "estimate [low, high]" quoted in the README, ``docs/`` or the studies' READMEs is one that
  REPORT.md or a STUDY.md prints (or one this file computes with the report's own functions), at
  the README's rounding.
- results/reference/README.md's two tables: each claim's row of both quick references' REPORT.md
  (bf16, fp32-fast), and the engine effect, recomputed from the runs' probe files.
- The few other numbers the prose quotes from the results files (the collapsed (c) seed 0, the
  era study's reuse test by test, the wall time, the runs the era study shares with the paper's
  protocol) are recomputed from the committed files.
- What the README, the studies' README and the reference README say of the start share, (d)'s
  drops, the center line and the claims the quick references cannot judge is what the reports
  print (issue 37).
- The README's timings table keeps one short row per command and CPU kind.
- Every file path, module path, README section, ``SPEC §`` section, ``dqnrobot`` command and
  method named in README.md and ``docs/`` exists.
"""

from __future__ import annotations

import json
import re
from functools import cache
from pathlib import Path

import pandas as pd
import pytest
import typer.main

from dqnrobot.analysis import claims, stats
from dqnrobot.analysis.results import load_evals, require_runs
from dqnrobot.cli import app
from dqnrobot.config import load_config
from dqnrobot.experiment.study import Study, load_study

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
REPORT = REPO / "results/paper/REPORT.md"
STUDIES = REPO / "results/studies"
#: The quick protocol's reference runs: bf16 (AMX) beside the paper's, fp32-fast (AVX2) below.
REFERENCE = REPO / "results/reference"
REFERENCE_FP32 = REFERENCE / "fp32-fast"
PAPER_METHODS = ("method-a", "method-b", "method-c", "method-d")

DOCS = [README, *sorted((REPO / "docs").rglob("*.md"))]
#: Files whose quoted intervals must come from a report (the docs and the studies' prose).
QUOTING = [
    *DOCS,
    STUDIES / "README.md",
    *sorted(STUDIES.glob("*/README.md")),
    REFERENCE / "README.md",
]


# --- numbers as the reports and the prose print them ---------------------------------------------

NUM = r"[+\-−]?\d[\d,]*(?:\.\d+)?"
TRIPLE = re.compile(rf"({NUM}) \[({NUM}), ({NUM})\]")


def _value(text: str) -> float:
    return float(text.replace("−", "-").replace(",", "").replace("+", ""))


def _decimals(text: str) -> int:
    return len(text.split(".")[1]) if "." in text else 0


def _matches(quoted: str, printed: str) -> bool:
    """``quoted`` is ``printed`` rounded to ``quoted``'s decimals (either way at a half, as the
    printed value is itself rounded)."""
    d = _decimals(quoted)
    return d <= _decimals(printed) and abs(_value(quoted) - _value(printed)) <= 0.5 * 10**-d + 1e-9


def _same_triple(quoted: tuple[str, ...], printed: tuple[str, ...]) -> bool:
    return all(_matches(q, p) for q, p in zip(quoted, printed, strict=True))


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


@cache
def _report_summary(report: Path = REPORT) -> dict[str, dict[str, str]]:
    """A REPORT.md's summary table, by claim, plus each claim's one-start line ("the paper's
    measure ... : E (95 % CI [L, H], P = p) -> verdict")."""
    text = report.read_text()
    summary = text.split("\n## Summary\n", 1)[1].split("\n## ", 1)[0]
    detail = text.split("\n## Claims in detail\n", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, dict[str, str]] = {}
    for line in summary.splitlines():
        c = _cells(line)
        if len(c) == 8 and re.fullmatch(r"C\d", c[0]):
            lo, hi = re.fullmatch(rf"\[({NUM}), ({NUM})\]", c[4]).groups()
            verdict = c[7].strip("*")
            rows[c[0]] = dict(est=c[3], lo=lo, hi=hi, p=c[5], seeds=c[6], verdict=verdict)
    for section in re.split(r"\n### ", detail)[1:]:
        claim = section.split(":", 1)[0]
        m = re.search(
            rf"the paper's measure \(one test run per test from a random start\): ({NUM}) "
            rf"\(95 % CI \[({NUM}), ({NUM})\], P = ([\d.]+)\) -> ([a-z ]+)",
            section,
        )
        if m and claim in rows:
            rows[claim]["one_start"] = m.groups()
    return rows


@cache
def _c4_without_c_seed_0() -> stats.Comparison:
    """C4's statistic with (c)'s seed 0 left out, by the report's own functions."""
    runs = [r for r in require_runs(REPO / "results/paper", True) if r.method in PAPER_METHODS]
    scores, measure = claims.scores_per_test(runs, load_evals(runs))
    assert measure == "probe"
    scores = scores[~((scores["method"] == "method-c") & (scores["seed"] == 0))]
    w = claims.late_window(50)
    return stats.compare(
        claims.per_seed(scores, "method-d", window=w), claims.per_seed(scores, "method-c", window=w)
    )


@cache
def _printed_triples() -> list[tuple[str, str, str]]:
    """Every "E [L, H]" that the REPORT.md files (the paper's, both quick references') and the
    STUDY.md files print, and the ones computed here."""
    out: list[tuple[str, str, str]] = []
    reports = [REPORT, REFERENCE / "REPORT.md", REFERENCE_FP32 / "REPORT.md"]
    for path in [*reports, *sorted(STUDIES.glob("*/STUDY.md"))]:
        text = path.read_text()
        out += TRIPLE.findall(text)
        # The detail lines print "estimate E, 95 % CI [L, H]" and "E (95 % CI [L, H]".
        out += re.findall(rf"({NUM}),? \(?95 % CI \[({NUM}), ({NUM})\]", text)
        out += re.findall(rf"mean ({NUM}) \(95 % CI \[({NUM}), ({NUM})\]", text)
    c = _c4_without_c_seed_0()
    out.append(tuple(f"{v:.1f}" for v in (c.estimate, *c.ci)))
    for e in _engine_effect().values():
        out.append(tuple(f"{v:.1f}" for v in (e.estimate, *e.ci)))
    return out


# --- the README's verdict table ------------------------------------------------------------------


def _marked_table(path: Path, marker: str) -> dict[str, list[str]]:
    """The rows of the table after the line ``<!-- {marker}: ... -->``, by their first cell."""
    lines = path.read_text().splitlines()
    start = next(i for i, s in enumerate(lines) if s.startswith(f"<!-- {marker}:"))
    rows = {}
    for line in lines[start + 1 :]:
        if not line.startswith("|"):
            break
        c = _cells(line)
        rows[c[0]] = c
    return rows


def _triple(cell: str, claim: str) -> tuple[str, ...]:
    """The (estimate, low, high) that ``cell`` quotes as "E [L, H]"."""
    m = re.fullmatch(rf"({NUM}) \[({NUM}), ({NUM})\]", cell)
    assert m, f"{claim}: {cell!r} is not 'estimate [low, high]'"
    return m.groups()


def _readme_table() -> dict[str, list[str]]:
    rows = _marked_table(README, "verdicts")
    return {k.split()[0]: c for k, c in rows.items() if re.match(r"C\d ", k)}


def test_the_readme_verdict_table_is_reports_summary() -> None:
    report, readme = _report_summary(), _readme_table()
    assert set(readme) == set(report) == {f"C{i}" for i in range(1, 8)}
    for claim, row in readme.items():
        want = report[claim]
        quoted = _triple(row[2], claim)
        assert _same_triple(quoted, (want["est"], want["lo"], want["hi"])), (claim, row[2])
        assert row[3] == want["p"], claim
        assert row[4] == want["seeds"], claim
        assert row[5] == want["verdict"], claim
        if "one_start" in want:
            est, lo, hi, p, verdict = want["one_start"]
            m = re.fullmatch(rf"({NUM}) \[({NUM}), ({NUM})\], P ([\d.]+), ([a-z ]+)", row[6])
            assert m, f"{claim}: {row[6]!r}"
            assert _same_triple(m.groups()[:3], (est, lo, hi)), (claim, row[6])
            assert (m.group(4), m.group(5)) == (p, verdict), claim
        else:
            assert row[6] == "—", claim


def test_the_c4_reading_without_cs_seed_0_is_what_the_readme_says() -> None:
    c = _c4_without_c_seed_0()
    quoted = f"+{c.estimate:.1f} [{c.ci[0]:.1f}, {c.ci[1]:.1f}], {c.n_x} vs {c.n_y} seeds"
    assert quoted in _flat(README)
    assert stats.equivalence_verdict(c, 300.0) == "inconclusive"


# --- the quick protocol on both engines (results/reference/README.md) ----------------------------


def test_the_engines_table_is_both_references_summaries() -> None:
    table = _marked_table(REFERENCE / "README.md", "engines")
    claims_quoted = {k: v for k, v in table.items() if re.fullmatch(r"C\d", k)}
    assert set(claims_quoted) == {f"C{i}" for i in range(1, 8)}
    for name, cells in claims_quoted.items():
        for report, quoted, verdict in (
            (REFERENCE / "REPORT.md", cells[1], cells[2]),
            (REFERENCE_FP32 / "REPORT.md", cells[3], cells[4]),
        ):
            want = _report_summary(report)[name]
            triple = (want["est"], want["lo"], want["hi"])
            assert _same_triple(_triple(quoted, name), triple), (name, quoted)
            assert verdict == want["verdict"], (name, report)


ENGINES = ("bf16", "fp32-fast")


@cache
def _engine_effect() -> dict[str, stats.Comparison]:
    """Per method: fp32-fast against bf16 over seeds, on the probe's mean reward over the quick
    protocol's tests (bf16: results/paper's runs cut after those tests, whose first tests the
    bf16 quick reference runs are, tests/test_published_results.py; fp32-fast: the runs of
    results/reference/fp32-fast), by the report's own functions."""
    window = (1, load_config("method-d", "quick").num_tests)
    scores = {}
    for engine, folder in zip(ENGINES, (REPO / "results/paper", REFERENCE_FP32), strict=True):
        runs = [r for r in require_runs(folder) if r.method in PAPER_METHODS]
        scores[engine], measure = claims.scores_per_test(runs, load_evals(runs))
        assert measure == "probe", folder
    out = {}
    for method in PAPER_METHODS:
        bf16, fp32 = (claims.per_seed(scores[e], method, window=window) for e in ENGINES)
        assert len(bf16) == len(fp32) == 5, method
        out[method] = stats.compare(fp32, bf16)
    return out


def test_the_engine_effect_is_computed_from_the_runs_probe_files() -> None:
    table = _marked_table(REFERENCE / "README.md", "engine effect")
    quoted = {k: v for k, v in table.items() if k.startswith("(")}
    assert set(quoted) == {f"({m[-1]})" for m in PAPER_METHODS}
    for method, c in _engine_effect().items():
        cells = quoted[f"({method[-1]})"]
        assert cells[1:5] == [
            claims.fmt(c.mean_y),
            claims.fmt(c.mean_x),
            f"{claims.fmt(c.estimate)} {claims.fmt_ci(c.ci)}",
            f"{c.p_improvement:.2f}",
        ], method


@pytest.mark.parametrize("doc", QUOTING, ids=lambda p: str(p.relative_to(REPO)))
def test_every_quoted_interval_is_printed_by_a_report(doc: Path) -> None:
    printed = _printed_triples()
    text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
    missing = [
        " ".join(q) for q in TRIPLE.findall(text) if not any(_same_triple(q, p) for p in printed)
    ]
    assert not missing, f"{doc.name} quotes intervals no report prints: {missing}"


# --- the other numbers the prose quotes ----------------------------------------------------------


def _flat(path: Path) -> str:
    """The text of ``path`` with every run of whitespace as one space (prose wraps anywhere)."""
    return " ".join(path.read_text().split())


def _evals(folder: str) -> pd.DataFrame:
    return pd.read_csv(REPO / folder / "evals.csv")


def _thousands(v: float) -> str:
    return f"{v:,.0f}".replace("-", "−")


def test_the_collapsed_c_seed_0_is_quoted_from_its_files() -> None:
    runs = [r for r in require_runs(REPO / "results/paper", True) if r.method in PAPER_METHODS]
    scores, _ = claims.scores_per_test(runs, load_evals(runs))
    s = scores[(scores["method"] == "method-c") & (scores["seed"] == 0)].set_index("test_number")
    r = s["reward"]
    fired = int(_evals("results/paper/method-c/seed-0")["reuse_fired"].sum())
    at = ", ".join(f"{_thousands(r[t])} at test {t}" for t in (5, 31, 46))
    readme = _flat(README)
    assert f"fired at {fired} of its {len(r)} tests" in readme
    assert (
        f"swings from {_thousands(r.min())} to {_thousands(r.max())} ({at}), "
        f"{_thousands(r.mean())} over the run" in readme
    )
    study = _flat(REPO / "docs/choices/study.md")
    assert f"fired at {fired}, and its probe mean" in study
    assert (
        f"swings from {_thousands(r.min())} to {_thousands(r.max())} (mean {_thousands(r.mean())})"
        in study
    )


def test_the_era_studys_reuse_is_quoted_from_its_files() -> None:
    cell = "results/studies/era/rmsprop-plain/method-c"
    text = _flat(STUDIES / "era/README.md")
    e0, e1, e2 = (_evals(f"{cell}/seed-{k}").set_index("test") for k in range(3))
    # Seed 0: 2,950 at test 5, then reuse at each of the 15 tests after it.
    assert e0.loc[5, "reward"] == 2950 and e0.loc[6:20, "reuse_fired"].all()
    assert "scored 2,950" in text and "each of the 15 tests after it (tests 6–20)" in text
    # Seed 1: rose at test 6, ends at 3,000, reuse fired after the rise exactly at tests 9, 16.
    assert (e1.loc[6, "reward"], e1.loc[20, "reward"]) == (2980, 3000)
    after = e1.loc[7:]
    assert list(after.index[after["reuse_fired"] == 1]) == [9, 16]
    assert list(e1.loc[[9, 16], "reward"]) == [-10, -10]
    assert list(e1.loc[[9, 16], "start_index"]) == [21, 10]
    assert "rose at test 6 (2,980) and ends at 3,000 at test 20" in text
    assert "−10 at test 9 (start 21, one only reversing survives) and at test 16 (start 10)" in text
    # Seed 2: reuse at 11 of 20 tests; first at or above 2,930 at test 19.
    assert int(e2["reuse_fired"].sum()) == 11 and e2.index[e2["reward"] >= 2930][0] == 19
    assert "reuse fire at 11 of its 20 tests and reached 2,930 only at test 19" in text


@pytest.mark.parametrize("method", ["method-b", "method-c"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_era_cell_shares_its_runs_with_the_paper_protocol(method: str, seed: int) -> None:
    """What README and study.md say: the era cell's (b), (c) seeds 0–2 are the paper runs' first
    20 tests, bit for bit (not independent evidence)."""
    era = REPO / f"results/studies/era/rmsprop-plain/{method}/seed-{seed}"
    paper = REPO / f"results/paper/{method}/seed-{seed}"
    ce, cp = (json.loads((d / "config.json").read_text())["config"] for d in (era, paper))
    assert {k for k in ce.keys() | cp.keys() if ce.get(k) != cp.get(k)} == {"num_tests"}
    a = pd.read_csv(era / "evals.csv").drop(columns="wall_time")
    b = pd.read_csv(paper / "evals.csv").drop(columns="wall_time")
    pd.testing.assert_frame_equal(a, b.iloc[: len(a)])
    pa = pd.read_csv(era / "probe.csv.xz").drop(columns="seconds")
    pb = pd.read_csv(paper / "probe.csv.xz").drop(columns="seconds")
    pd.testing.assert_frame_equal(pa, pb[pb["test"] <= pa["test"].max()])
    assert "bit for bit" in _flat(README)


def test_the_wall_times_are_reports() -> None:
    # The README's row is the paper's four methods' 20 runs: their rows of REPORT.md's table
    # (method-f/g, beyond the paper, have rows of their own there)
    report = REPORT.read_text()
    rows = re.findall(
        r"^\| \(([a-d])\) [^|]+ \| 5 \| [^|]+ \| [^|]+ \| [^|]+ \| (\d+):(\d\d):(\d\d) \| "
        r"([\d.]+)% \|$",
        report,
        flags=re.M,
    )
    assert [r[0] for r in rows] == ["a", "b", "c", "d"]
    # the sum of the 20 runs' last wall_time, as the report's "All runs together" sums them
    seconds = int(
        sum(
            pd.read_csv(f)["wall_time"].iloc[-1]
            for m in "abcd"
            for f in sorted((REPO / f"results/paper/method-{m}").glob("seed-*/evals.csv"))
        )
    )
    total = f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"
    shares = [float(r[4]) for r in rows]
    probe = f"{min(shares):.1f}–{max(shares):.1f} %"
    assert f"{total} (h:mm:ss) of runs" in _flat(README)
    speed = _flat(REPO / "docs/choices/speed.md")
    assert f"{total} (h:mm:ss) of runs" in speed and f"the probe {probe}" in speed
    assert f"The probe's share of the paper protocol's wall time, {probe} per method" in speed
    assert f"the probe at {probe}" in _flat(REPO / "docs/choices/study.md")


# --- paths, commands and methods that exist ------------------------------------------------------

#: A token names a repository file when it has one of these endings, or ends with "/".
FILE_ENDINGS = (".py", ".toml", ".md", ".csv", ".cpp", ".h", ".sh", ".json", ".png", ".xz", ".txt")
#: Folders a doc's short paths are relative to (``agent/network.py``, ``csrc/``, ``backends/``).
BASES = [
    "",
    "dqnrobot",
    "dqnrobot/agent",
    "dqnrobot/agent/engine",
    "dqnrobot/experiment",
    "dqnrobot/analysis",
]
#: Under results/ only the published folders are files of the repository; the rest are outputs.
PUBLISHED = ("results/paper", "results/studies", "results/reference", "results/README.md")


def _path_tokens(text: str) -> list[str]:
    spans = re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.S))
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)
    # A code block's line that begins with a placeholder describes a layout, not files.
    lines = [s for b in blocks for s in b.splitlines() if "<" not in (s.split() or [""])[0]]
    out = []
    for token in " ".join(spans + lines).split():
        token = token.lstrip("('\"").rstrip(",;:.)'\"")
        if (
            "/" not in token
            or any(ch in token for ch in "<>*{}$=~|[]")
            or token.startswith(("/", "http", ".venv", "path/to", "ray:"))
        ):
            continue
        if not (token.endswith("/") or token.endswith(FILE_ENDINGS)):
            continue
        if token.startswith("results/") and not token.startswith(PUBLISHED):
            continue
        out.append(token)
    return out


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_path_named_exists(doc: Path) -> None:
    text = doc.read_text()
    missing = [
        t for t in _path_tokens(text) if not any((REPO / base / t).exists() for base in BASES)
    ]
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if target.startswith(("http:", "https:", "mailto:", "#")):
            continue
        if not (doc.parent / target.split("#")[0]).exists():
            missing.append(target)
    assert not missing, f"{doc.name} names files that do not exist: {missing}"


def _commands() -> dict[str, set[str]]:
    group = typer.main.get_command(app)
    out = {}
    for name, cmd in group.commands.items():
        out[name] = set(getattr(cmd, "commands", {}))
    return out


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_dqnrobot_command_named_exists(doc: Path) -> None:
    commands = _commands()
    assert {"run", "evaluate", "plot", "report", "study", "bench"} <= set(commands)
    wrong = []
    for cmd, sub in re.findall(r"\bdqnrobot ([a-z][a-z-]*)(?: ([a-z][a-z-]*))?", doc.read_text()):
        if cmd not in commands:
            wrong.append(cmd)
        elif commands[cmd] and sub not in commands[cmd]:
            wrong.append(f"{cmd} {sub}")
    assert not wrong, f"{doc.name} names commands that do not exist: {wrong}"


def _method_letters() -> list[str]:
    return sorted(p.stem[-1] for p in (REPO / "experiments").glob("method-?.toml"))


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_method_named_exists_and_ranges_name_them_all(doc: Path) -> None:
    text = doc.read_text()
    letters = _method_letters()
    unknown = sorted(set(re.findall(r"\bmethod-([a-z])\b", text)) - set(letters))
    assert not unknown, f"{doc.name} names methods that do not exist: {unknown}"
    ends = re.findall(r"method-a(?:\.\.| … | \.\.\. )(?:`?method-)?([a-z])", text)
    assert all(e == letters[-1] for e in ends), (
        f"{doc.name}: a range ends before method-{letters[-1]}"
    )


# --- one fact, one place -------------------------------------------------------------------------


def test_the_layout_tree_lives_in_architecture_only_and_names_every_module() -> None:
    arch = (REPO / "docs/ARCHITECTURE.md").read_text()
    for doc in DOCS:
        if doc.name != "ARCHITECTURE.md":
            assert not re.search(r"^dqnrobot/cli\.py\s", doc.read_text(), flags=re.M), doc.name
    modules = {p.name for p in (REPO / "dqnrobot").rglob("*.py") if p.name != "__init__.py"} - {
        "__main__.py"
    }
    missing = sorted(m for m in modules if m not in arch)
    assert not missing, f"docs/ARCHITECTURE.md does not name {missing}"


def test_the_readme_is_a_front_door() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for heading in ("## Set up and test", "## Reproduce the paper", "## The answer"):
        assert heading in text
    # Speed figures live in docs/choices/speed.md only.
    for doc in (README, REPO / "docs/paper.md"):
        assert not re.search(r"steps/s|ms per update|update_speedup|\d\s?× faster", doc.read_text())


# --- what the prose makes of the numbers (issue 37) ----------------------------------------------


def _section(text: str, heading: str) -> str:
    return text.split(f"\n## {heading}", 1)[1].split("\n## ", 1)[0]


def test_the_readme_quotes_the_start_share_both_ways() -> None:
    """(d)'s start − network share over all 24 starts and over the 20 that need no reversing, as
    REPORT.md's table gives them, and what makes the difference: the starts no network escapes."""
    section = _section(REPORT.read_text(), "Beyond the paper: the start against the network")
    rows = {}
    for line in section.splitlines():
        c = _cells(line)
        if c[0].startswith("(d) ") and len(c) == 8:
            rows[c[1]] = (c[5], c[7])
    assert set(rows) == {"all 24", "20 (no reversing)"}
    readme = _flat(README)
    for starts, words in (("all 24", "over all 24 starts"), ("20 (no reversing)", "over the 20")):
        gap, verdict = rows[starts]
        est, lo, hi = (_thousands_or_float(v) for v in _triple(gap, starts))
        assert words in readme
        assert (
            f'{est} [{lo}, {hi}], 5 seeds, "{verdict}"' in readme
            or f'{est} [{lo}, {hi}], "{verdict}"' in readme
        ), (starts, gap, verdict)
    # the starts that make the difference: no network of any method got away from them
    assert _never_escaped_starts(section) == ["9", "21"]
    assert "The difference is starts 9 and 21, which no network escapes" in readme


def _thousands_or_float(v: str) -> str:
    """A report's number as the README writes it (a minus sign, not a hyphen)."""
    return v.replace("-", "−")


def _never_escaped_starts(section: str) -> list[str]:
    """The starts of REPORT.md's escape table that every method escaped in 0.00 of the tests."""
    lines = [s for s in section.splitlines() if s.startswith("| method | start ")]
    head = _cells(lines[0])
    table = section.split(lines[0], 1)[1].splitlines()[2:]
    rows = [_cells(s) for s in table if s.startswith("| (")]
    out = []
    for j, name in enumerate(head[1:-1], start=1):
        if all(r[j].startswith("0.00 [0.00, 0.00]") for r in rows):
            out.append(name.split()[1])
    return out


def test_the_readme_states_the_drop_analysis_null_and_finding() -> None:
    """The null (observed − expected has mean 0), why its interval lies below 0 (the draws'
    hits of the starts no network escapes) and the clean finding (0 probe drops), each as
    REPORT.md computes them."""
    section = _section(REPORT.read_text(), "Beyond the paper: (d)'s late drops (§7)")
    flat = " ".join(section.split())
    m = re.search(
        rf"Starts (\d+) and (\d+), from which no \(d\) network got away at any test: the draws "
        rf"hit them (\d+) times in (\d+) \(seed × test\), against ({NUM}) with a uniform draw, "
        rf"and (\d+) of those \d+ tests were drops\. Of observed − expected over tests 1–50, "
        rf"({NUM}) drops in all 5 seeds together, ({NUM}) fall at those starts",
        flat,
    )
    assert m, "REPORT.md's drop section lacks its reading of the draws"
    a, b, hits, draws, expected, dropped, gap, gap_at = m.groups()
    assert (a, b) == ("9", "21") and hits == dropped
    probe = re.search(r"dropped in (\d+) of the (\d+) tests", flat)
    assert probe and probe.group(2) == draws
    readme = _flat(README)
    assert "observed − expected has mean 0" in readme
    assert f"{hits} times in {draws} against {expected} expected" in readme
    assert (
        f"({_thousands_or_float(gap_at)} of observed − expected's {_thousands_or_float(gap)} drops"
        in readme
    )
    assert f"the probe's mean dropped in {probe.group(1)} of (d)'s {probe.group(2)} tests" in readme
    assert probe.group(1) == "0"


def _experiment2_rows(study: Path) -> dict[tuple[str, str], dict[str, str]]:
    """A STUDY.md's "Experiment 2 in every cell" table: (cell, method) -> collisions, share,
    verdict."""
    section = _section(study.read_text(), "Experiment 2 in every cell")
    out = {}
    for line in section.splitlines():
        c = _cells(line)
        if line.startswith("| `") and len(c) == 7:
            out[(c[0].strip("`"), c[1])] = {
                "collisions": c[2],
                "share": c[4].split()[0],
                "verdict": c[5].strip("*"),
            }
    return out


def test_the_studies_readme_says_what_the_center_line_does() -> None:
    """The camera study's collision-free shares: the line moves them by 0.01–0.03 under our
    camera, and (b)'s from 0.65 to 0.47 (supported -> inconclusive) under the Webots camera."""
    rows = _experiment2_rows(STUDIES / "camera/STUDY.md")

    def free(cell: str, method: str) -> float:
        hit, total = map(int, rows[(cell, method)]["collisions"].split("/"))
        return 1 - hit / total  # every seed drives every start once: the mean over seeds

    line = {
        (cam, m): abs(free(f"camera-{cam}_line-on", m) - free(f"camera-{cam}_line-off", m))
        for cam in ("ours", "webots")
        for m in ("method-a", "method-b")
    }
    ours = sorted(round(line[("ours", m)], 2) for m in ("method-a", "method-b"))
    text = _flat(STUDIES / "README.md")
    assert f"The line moves the shares by {ours[0]:.2f}–{ours[1]:.2f} under ours" in text
    camera = _flat(REPO / "docs/choices/camera.md")
    assert f"The line moves the shares by {ours[0]:.2f}–{ours[1]:.2f} under ours" in camera
    b_shares = [rows[(f"camera-webots_line-{x}", "method-b")]["share"] for x in ("off", "on")]
    assert "(b)'s from {} (no line) to {} (line)".format(*b_shares) in camera
    for m, letter in (("method-b", "b"), ("method-a", "a")):
        off, on = (rows[(f"camera-webots_line-{x}", m)] for x in ("off", "on"))
        quoted = f"({letter})'s from {off['share']}"
        assert f"{quoted} (no line)" in text or f"{quoted} to {on['share']}" in text, m
        assert f"to {on['share']}" in text, m
    b_off, b_on = (rows[(f"camera-webots_line-{x}", "method-b")] for x in ("off", "on"))
    assert (b_off["verdict"], b_on["verdict"]) == ("supported", "inconclusive")
    assert f'its verdict from "{b_off["verdict"]}" to "{b_on["verdict"]}"' in text
    a_off, a_on = (rows[(f"camera-webots_line-{x}", "method-a")] for x in ("off", "on"))
    assert f'("{a_off["verdict"]}" to "{a_on["verdict"]}")' in text
    # and the camera's own effect: ours against Webots, with the line and without it
    moves = {
        (m, x): free(f"camera-ours_line-{x}", m) - free(f"camera-webots_line-{x}", m)
        for m in ("method-a", "method-b")
        for x in ("on", "off")
    }
    assert (
        f"(b)'s share by {moves[('method-b', 'on')]:.2f} with the line and "
        f"{moves[('method-b', 'off')]:.2f} without it, (a)'s by {moves[('method-a', 'on')]:.2f} "
        f"and {moves[('method-a', 'off')]:.2f}"
    ) in text
    assert "hardly does" not in text


def test_the_reference_readme_says_which_claims_it_cannot_judge() -> None:
    """C5–C7 rest on files the quick references do not publish: the README says so, and they
    are indeed not there."""
    text = _flat(REFERENCE / "README.md")
    assert "Every claim gets the same verdict" not in text
    assert "Only C1–C4 can be judged from what is published here" in text
    for pattern in ("eval-*.csv", "trajectories.csv*", "target.pt"):
        assert not list(REFERENCE.rglob(pattern)), pattern


def test_the_beyond_methods_rows_that_repeat_runs_read_n_a() -> None:
    """REPORT.md marks (f) ≈ (d) over tests 1–20 and (g) − (b) as identities, and the files
    agree: (f) repeats (d) through test ps_until_test, and (g)'s reuse never fired."""
    from dqnrobot.analysis.results import repeated_tests

    runs = [r for r in require_runs(REPO / "results/paper", True)]
    evals = load_evals(runs)
    ps = {int(r.config["ps_until_test"]) for r in runs if r.method == "method-f"}
    assert ps == {20}
    assert set(repeated_tests(evals, None, "method-f", "method-d").values()) == ps
    assert set(repeated_tests(evals, None, "method-g", "method-b").values()) == {50}
    assert not evals.loc[evals["method"] == "method-g", "reuse_fired"].any()
    report = REPORT.read_text()
    for row in ("| (f) keeps (d)'s early gain: (f) ≈ (d) | 1–20 |", "| (g) learns better than (b)"):
        line = next(s for s in report.splitlines() if s.startswith(row))
        assert "**n/a: the same runs over these tests**" in line, row
    assert 'REPORT.md marks those rows "n/a: the same runs over these tests"' in _flat(README)


# --- the README's timings table ------------------------------------------------------------------

#: A row of the timings table is one command on one CPU kind: no history.
TIMING_ROW_CHARS = 200


def test_the_timings_table_has_one_short_row_per_command_and_cpu() -> None:
    rows = _marked_table(README, "timings")
    lines = [
        s
        for s in README.read_text().splitlines()
        if s.startswith("| `make") or s.startswith("| any")
    ]
    assert lines and all(len(s) <= TIMING_ROW_CHARS for s in lines), max(lines, key=len)
    body = [c for k, c in rows.items() if k not in ("command", "---")]
    assert all(len(c) == 4 for c in body)
    pairs = [(c[0], c[1]) for c in body]
    assert len(pairs) == len(set(pairs)), "one row per command and CPU kind"
    kinds = {c[1] for c in body}
    # the CPU kinds are named by what decides the engine, not by the vendor alone
    assert all(":" in k or k == "aarch64" for k in kinds), kinds
    # the history lives in speed.md
    assert "## The README's timings, in full" in (REPO / "docs/choices/speed.md").read_text()


# --- module paths, README sections and SPEC sections ---------------------------------------------

#: A module or source path, anywhere in the text (prose too), e.g. dqnrobot/agent/learner.py.
MODULE_PATH = re.compile(r"(?<![\w./<-])((?:[\w-]+/)+[\w-]+\.(?:py|cpp|h|toml))\b")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_module_path_named_exists(doc: Path) -> None:
    """Every ``dir/…/name.py`` (``.cpp``, ``.h``, ``.toml``) a doc names, in prose as in code, is
    a file of the repository (relative to its root or to one of ``BASES``)."""
    text = doc.read_text()
    missing = sorted(
        {
            p
            for p in MODULE_PATH.findall(text)
            if not p.startswith(("results/", "tmp/"))
            and not any((REPO / base / p).exists() for base in BASES)
            and not (doc.parent / p).exists()
        }
    )
    assert not missing, f"{doc.name} names module paths that do not exist: {missing}"


def _readme_headings() -> set[str]:
    return {s[3:].strip() for s in README.read_text().splitlines() if s.startswith("## ")}


def test_every_readme_section_named_exists() -> None:
    """README "X" / README, "X" / the README's "X": X is one of the README's sections."""
    headings = _readme_headings()
    wrong = []
    for doc in [*DOCS, *QUOTING]:
        text = " ".join(doc.read_text().split())
        for name in re.findall(r"README(?:'s|,)? \"([^\"]+)\"", text):
            if name not in headings:
                wrong.append(f"{doc.name}: {name}")
    assert not wrong, f"README sections that do not exist: {wrong}"


SPEC_MD = REPO.parent / "shared/SPEC.md"


def test_spec_citations_resolve_in_the_repository() -> None:
    """Code and docs cite "SPEC §1" to "§3" only; docs/spec.md holds each, and its quote of §3 is
    the specification's where SPEC.md is beside the checkout."""
    cited = set()
    for path in [*REPO.glob("dqnrobot/**/*.py"), *REPO.glob("tests/*.py"), *DOCS]:
        cited |= set(re.findall(r"SPEC §(\d+)", path.read_text()))
    assert cited <= {"1", "2", "3"}, cited
    spec = (REPO / "docs/spec.md").read_text()
    quoted = re.findall(r"^- (C\d): (.+?)(?=\n- C\d:|\n\n)", spec, flags=re.M | re.S)
    assert [k for k, _ in quoted] == [f"C{i}" for i in range(1, 8)]
    if SPEC_MD.is_file():
        source = " ".join(SPEC_MD.read_text().split())
        for key, claim in quoted:
            assert f"- {key}: {' '.join(claim.split())}" in source, key
    assert "[SPEC §3](docs/spec.md)" in README.read_text()


def test_the_lowest_probe_ratios_are_reports() -> None:
    """method-g's rule never fired: the lowest ratio per seed the docs quote is REPORT.md's."""
    flat = " ".join(REPORT.read_text().split())
    m = re.search(
        rf"Best-target reuse fired in none of the (\d+) \(g\) runs\..*?: ({NUM})–({NUM}), never "
        rf"below ({NUM})\. .*?a `reuse_threshold` of at least ({NUM})",
        flat,
    )
    assert m, "REPORT.md's method-g section lacks the ratio that explains why reuse never fired"
    runs, lo, hi, threshold, needed = m.groups()
    assert (runs, threshold) == ("5", "0.30") and float(lo) > float(threshold)
    for doc in (REPO / "docs/choices/study.md", REPO / "results/paper/README.md"):
        assert f"per seed, {lo}–{hi}" in _flat(doc) or f"per seed {lo}–{hi}" in _flat(doc), doc
    assert f"a `reuse_threshold` of at least {needed}" in _flat(REPO / "docs/choices/study.md")


def test_world_md_quotes_the_era_wheels_motion_as_measured() -> None:
    """docs/choices/world.md's table of the era's wheels (slip 0.1) on the open floor is what
    dqnrobot.analysis.worlds.action_spread measures for the world study's "era" level."""
    from dqnrobot.analysis.worlds import STUDY_WORLDS, action_spread

    era = dict(STUDY_WORLDS)["era"]
    rows = _marked_table(REPO / "docs" / "choices" / "world.md", "era-spread")
    measured = action_spread(era, 400)
    assert set(rows) - {"action", "---"} == set(measured)
    for action, m in measured.items():
        travel = f"{m['travel_mean_cm']:.2f} ± {m['travel_sd_cm']:.2f}"
        turn = f"{m['turn_mean_deg']:.2f} ± {m['turn_sd_deg']:.2f}"
        assert rows[action][1:] == [travel, turn], action


def test_readme_quotes_the_worlds_likeness_as_measured() -> None:
    """The README's two numbers of how alike the worlds are: the share of pixels of the same
    class from the 8's test starts (mount body, the Webots preset) and the largest sensor
    difference, as dqnrobot.analysis.worlds measures them."""
    from dqnrobot.analysis.worlds import frames_side_by_side, sensors_side_by_side

    text = " ".join(README.read_text().split())
    agreement = frames_side_by_side(track="figure8", mount="body")["agreement"]
    sensors = sensors_side_by_side(track="figure8")["max_difference"]
    assert f"agree in {100 * agreement:.1f} % of their pixels' classes" in text
    assert f"distance sensors within {1000 * sensors:.2f} mm" in text


def _world_study_runs(study: Study) -> tuple[int, int]:
    """(finished, planned) runs of the world study: the seed folders with DONE under
    results/studies/world, and the grid its study file plans."""
    done = len(list((STUDIES / "world").glob("*/*/seed-*/DONE")))
    return done, sum(len(c.methods) for c in study.cells) * len(study.seeds)


def test_readme_counts_the_world_studys_finished_runs_as_committed() -> None:
    """The README's count of the world study's finished runs: the published seed folders with
    DONE under results/studies/world, of the grid its study file plans."""
    done, planned = _world_study_runs(load_study("world"))
    text = " ".join(README.read_text().split())
    match = re.search(r"(\d+) of its (\d+) runs are finished and published", text)
    assert match, "the README says how many of the world study's runs are finished"
    assert (int(match[1]), int(match[2])) == (done, planned)


#: How the README's per-world answer names each level of the world study's factor.
WORLD_PHRASES = {
    "world-ours": "in ours",
    "world-era": "with the era's wheels",
    "world-pybullet": "in the 3D world",
}


def _world_answer_line(key: str, by_cell: dict[str, str]) -> str:
    """One claim's line of the README's answer to "Is it our world?"."""
    parts = [
        f"{by_cell.get(cell, 'not tested')} {phrase}" for cell, phrase in WORLD_PHRASES.items()
    ]
    verdicts = list(by_cell.values())
    same = "yes" if len(verdicts) == len(WORLD_PHRASES) and len(set(verdicts)) == 1 else "no"
    return f"- {key}: {', '.join(parts)}; the same in every world: {same}."


def test_readme_answers_is_it_our_world_per_claim_only_once_the_study_is_finished() -> None:
    """Issue 35: once every planned run of the world study is finished and published, the README's
    answer has one line per claim with its verdict in each world, as STUDY.md's tables compute
    them from the published files; before that it says the question is not answered yet and
    gives no verdict per world."""
    from dqnrobot.analysis.study_report import study_verdicts

    study = load_study("world")
    assert {c.name for c in study.cells} == set(WORLD_PHRASES)
    done, planned = _world_study_runs(study)
    text = README.read_text()
    section = text.split("**Is it our world?", 1)[1].split("\n## ", 1)[0]
    if done < planned:
        assert section.startswith(" Not answered yet.**")
        assert not re.search(r"^- C\d: ", section, re.MULTILINE)
        return
    for key, by_cell in study_verdicts(study, STUDIES / "world").items():
        assert _world_answer_line(key, by_cell) in section, key
