"""STUDY.md: every claim of SPEC §3 in every cell of a study, and two figures.

Each cell is an ordinary results directory, so its claims are those of ``dqnrobot report``
(:func:`dqnrobot.analysis.claims.evaluate_claims`, the same statistics, measures and verdict
rules); a claim whose methods a cell did not train is marked as not tested there. Beside the
verdicts, each method's interquartile mean (IQM, rliable's aggregate) of its per-test score with a
95 % bootstrap CI over seeds. Figures (``<out>/figures/``): ``study_claims`` (claims x cells,
coloured by verdict) and ``study_rewards`` (Fig. 8's curves, cells x methods).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.patches  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from dqnrobot.analysis import stats  # noqa: E402
from dqnrobot.analysis.camera_view import (  # noqa: E402
    CLASSES,
    VIEW_TRACKS,
    above_horizon_share,
    class_shares,
    nearest_floor,
    roadless_frames,
    start_frames,
)
from dqnrobot.analysis.claims import (  # noqa: E402
    TRAINING_COURSE,
    Claim,
    claim_c6,
    evaluate_claims,
    final_net_values,
    fmt,
    fmt_ci,
    methods_needed,
    paper_probe,
    scores_per_test,
)
from dqnrobot.analysis.experiment2 import TEST_COURSE  # noqa: E402
from dqnrobot.analysis.figures import reward_matrix  # noqa: E402
from dqnrobot.analysis.results import (  # noqa: E402
    atomic_write_text,
    load_eval,
    load_evals,
    method_label,
    methods_of,
    repeated_tests,
    reversal_starts,
)
from dqnrobot.config import CAMERA_PRESETS  # noqa: E402
from dqnrobot.errors import DqnRobotError  # noqa: E402
from dqnrobot.experiment.machines import trained_on  # noqa: E402
from dqnrobot.experiment.study import Cell, Study  # noqa: E402
from dqnrobot.layout import Run, find_runs  # noqa: E402

NOT_TESTED = "not tested"
_VERDICT_COLOURS = {
    stats.SUPPORTED: "#4caf50",
    stats.NOT_SUPPORTED: "#e57373",
    stats.INCONCLUSIVE: "#bdbdbd",
    NOT_TESTED: "#ffffff",
    stats.SAME_RUNS: "#90caf9",
}
CLAIM_KEYS = ("C1", "C2", "C3", "C4", "C5", "C6", "C7")


def _cell_claims(study_out: Path, cell: Cell) -> dict[str, Claim | None]:
    """Each claim in one cell, or None where the cell lacks a method the claim compares or the
    files it reads (C6 before ``dqnrobot evaluate``: no seed measured is no test, not a verdict
    of "inconclusive" that "One verdict in every cell?" would count)."""
    cell_dir = study_out / cell.name
    runs = find_runs(cell_dir, finished=True) if cell_dir.is_dir() else []
    if not runs:
        return dict.fromkeys(CLAIM_KEYS)
    present = {r.method for r in runs}
    claims = {c.key: c for c in evaluate_claims(cell_dir, finished=True)}
    return {
        k: claims[k] if set(methods_needed(k)) <= present and claims[k].seeds != "0" else None
        for k in CLAIM_KEYS
    }


def _all_claims(study: Study, study_out: Path) -> dict[str, dict[str, Claim | None]]:
    """Each cell's claims (:func:`_cell_claims`), by cell name."""
    return {cell.name: _cell_claims(study_out, cell) for cell in study.cells}


def _score_tables(study_out: Path, cell: Cell) -> dict[str, tuple[np.ndarray, str]]:
    """{method: (seeds x tests score matrix, measure)} of one cell."""
    cell_dir = study_out / cell.name
    runs = find_runs(cell_dir, finished=True) if cell_dir.is_dir() else []
    if not runs:
        return {}
    scores, measure = scores_per_test(runs, load_evals(runs))
    out = {}
    for m in methods_of(runs):
        if (scores["method"] == m).any():
            out[m] = (reward_matrix(scores, m)[1], measure)
    return out


def _generalisation_rows(study: Study, study_out: Path) -> tuple[list[str], bool]:
    """Experiment 2 in every cell: the rows of the table (issue 28 item 1).

    Per cell and method: the final nets on the concave course, C6's statistic and rule applied
    to the method (:func:`dqnrobot.analysis.claims.claim_c6`), and, where the nets were driven on
    the 8 too, C5's per-seed collision share from the starts that need no reversing
    (:func:`dqnrobot.analysis.claims.final_net_values`), mean over seeds with its CI. The flag:
    whether any method of any cell was driven on the concave course.
    """
    rows, any_eval = [], False
    for cell in study.cells:
        cell_dir = study_out / cell.name
        runs = find_runs(cell_dir, finished=True) if cell_dir.is_dir() else []
        for m in methods_of(runs):
            ev = load_eval(cell_dir, m, TEST_COURSE)
            if ev is None or ev.empty:
                concave = ["—", "—", "—", "—"]
            else:
                any_eval = True
                c = claim_c6(cell_dir, runs, method=m)
                rev = ev[ev["start_index"].isin(reversal_starts(TEST_COURSE))]
                concave = [
                    f"{int(ev['collided'].sum())}/{len(ev)}",
                    f"{int(rev['collided'].sum())}/{len(rev)}",
                    f"{fmt(c.estimate, 2)} {fmt_ci(c.ci, 2)} ({c.seeds})",
                    f"**{c.verdict}**",
                ]
            ev8 = load_eval(cell_dir, m, TRAINING_COURSE)
            if ev8 is None or ev8.empty:
                eight = "—"
            else:
                v = final_net_values(ev8, "collided")
                eight = (
                    f"{fmt(float(v.mean()), 2)} {fmt_ci(stats.bootstrap_mean_ci(v), 2)} ({len(v)})"
                )
            rows.append(f"| `{cell.name}` | {m} | " + " | ".join([*concave, eight]) + " |")
    return rows, any_eval


def _repeat_rows(
    study: Study, study_out: Path, claims: dict[str, dict[str, Claim | None]]
) -> list[str]:
    """Where a claim's two methods ran the same runs for a while (:func:`.results.repeated_tests`:
    a (c) run can be its seed's (b) run until its best-target reuse first fires): per cell and
    claim of C1–C4, how many of the claim's tests each seed's two runs share."""
    rows = []
    for cell in study.cells:
        cell_dir = study_out / cell.name
        runs = find_runs(cell_dir, finished=True) if cell_dir.is_dir() else []
        if not runs:
            continue
        evals = load_evals(runs)
        probe = paper_probe(runs)
        for key in CLAIM_KEYS[:4]:
            c = claims[cell.name][key]
            if c is None:
                continue
            x, y = methods_needed(key)
            last = int(evals["test_number"].max())
            first, end = c.window if c.window is not None else (1, last)
            shared = repeated_tests(evals, probe, x, y)
            inside = {s: max(0, min(n, end) - first + 1) for s, n in shared.items()}
            if not any(inside.values()):
                continue
            per_seed = ", ".join(f"{s}: {n}" for s, n in inside.items())
            rows.append(
                f"| `{cell.name}` | {key} | ({y[-1]}), ({x[-1]}) | {first}–{end} | {per_seed} |"
            )
    return rows


#: A run's keys that change what its camera sees.
VIEW_KEYS: tuple[str, ...] = tuple(
    sorted({"camera_preset", "center_line", *(k for p in CAMERA_PRESETS.values() for k in p)})
)


def _view_runs(study: Study, study_out: Path) -> list[tuple[Cell, Run]]:
    """One finished run per cell and method, where the study's cells differ in what the camera
    sees (:data:`VIEW_KEYS`); none where every cell sees alike."""
    picked = []
    for cell in study.cells:
        cell_dir = study_out / cell.name
        runs = find_runs(cell_dir, finished=True) if cell_dir.is_dir() else []
        for m in methods_of(runs):
            picked.append((cell, min((r for r in runs if r.method == m), key=lambda r: r.seed)))
    seen = {tuple(repr(r.config.get(k)) for k in VIEW_KEYS) for _, r in picked}
    return picked if len(seen) > 1 else []


def _view_rows(study: Study, study_out: Path) -> list[str]:
    """What each cell's camera sees from the test starts: the rows of the table."""
    rows = []
    for cell, run in _view_runs(study, study_out):
        for track in VIEW_TRACKS:
            frames = start_frames(run.config, track)
            shares = class_shares(frames)
            mount = run.config.get("camera", "body")
            rows.append(
                f"| `{cell.name}` | {run.method} | `{mount}` | {track} | "
                + " | ".join(f"{100 * shares[c]:.1f}" for c in CLASSES)
                + f" | {roadless_frames(frames)}/{len(frames)}"
                + f" | {100 * above_horizon_share(run.config):.1f}"
                + f" | {fmt(nearest_floor(run.config), 2)} |"
            )
    return rows


def _repeat_section(
    study: Study, study_out: Path, claims: dict[str, dict[str, Claim | None]]
) -> list[str]:
    """STUDY.md's paragraph and table of runs that repeat each other (:func:`_repeat_rows`),
    or nothing when no runs do."""
    repeats = _repeat_rows(study, study_out, claims)
    if not repeats:
        return []
    return [
        "Runs that repeat each other: a run of one method that repeats the run of the same "
        "seed of the other row for row (evals.csv and the probe, the clock aside) is one "
        "measurement, not two, over the tests it repeats. A (c) run can repeat the (b) run of "
        "its seed until its best-target reuse first fires (test 1 always: reuse acts only "
        "after a test). Per seed, how many of the claim's tests the two runs share "
        f'(a claim whose runs are the same over all its tests reads "{stats.SAME_RUNS}" '
        "above):",
        "",
        "| cell | claim | methods | tests | tests the same, per seed |",
        "|---|---|---|---|---|",
        *repeats,
        "",
    ]


def render_study(study: Study, study_out: Path) -> str:
    """The markdown of STUDY.md (see :func:`write_study_report`): its sections in order."""
    all_claims = _all_claims(study, study_out)
    lines = [
        *_header_section(study, study_out),
        *_cells_section(study, study_out),
        *_claims_section(study, all_claims),
        *_agreement_section(study, all_claims),
        *_repeat_section(study, study_out, all_claims),
        *_scores_section(study, study_out),
        *_experiment2_section(study, study_out),
        *_view_section(study, study_out),
        "",
        "## Figures",
        "",
        "![claims x cells](figures/study_claims.png)",
        "",
        "![Fig. 8 per cell](figures/study_rewards.png)",
        "",
    ]
    return "\n".join(lines) + "\n"


def _header_section(study: Study, study_out: Path) -> list[str]:
    """The title, where the numbers come from, the study's description and protocol."""
    lines = [
        f"# Study `{study.name}`",
        "",
        f"Written by `dqnrobot report --study {study.path.name}` from `{study_out}`. "
        "Every number is computed from the results files of the cells' finished runs "
        "(a run still training is counted below, not used).",
        "",
    ]
    if study.description:
        lines += [study.description.strip(), ""]
    return [
        *lines,
        f"Protocol: {study.protocol or 'paper'}; keys of every cell: "
        + (", ".join(f"`{k} = {v!r}`" for k, v in study.base.items()) or "none")
        + f"; seeds {study.seeds[0]}–{study.seeds[-1]}.",
        "",
    ]


def _cells_section(study: Study, study_out: Path) -> list[str]:
    """The cells, their levels and how many of their runs are finished; then each level's keys."""
    factors = list(study.factors)
    lines = [
        "## Cells",
        "",
        "| cell | " + " | ".join(factors) + " | methods | runs finished | trained on |",
        "|---|" + "---|" * len(factors) + "---|---|---|",
    ]
    for cell in study.cells:
        runs = find_runs(study_out / cell.name) if (study_out / cell.name).is_dir() else []
        finished = [r.path for r in runs if r.done]
        lines.append(
            f"| `{cell.name}` | "
            + " | ".join(cell.levels[f] for f in factors)
            + f" | {', '.join(cell.methods)} | {len(finished)}/"
            f"{len(cell.methods) * len(study.seeds)} | {trained_on(finished)} |"
        )
    lines += [
        "",
        "Trained on: the CPUs of the finished runs' machines.csv. On one engine the sums still "
        "follow the CPU's kernels, so a seed trained on another CPU is another run of the same "
        "config, not the same run (docs/reliability.md).",
        "",
        "Levels:",
        "",
    ]
    for f, levels in study.factors.items():
        for lv, keys in levels.items():
            shown = ", ".join(f"`{k} = {v!r}`" for k, v in keys.items()) or "the defaults"
            lines.append(f"- {f} = {lv}: {shown}")
    return lines


def _claims_section(study: Study, all_claims: dict[str, dict[str, Claim | None]]) -> list[str]:
    """Claims x cells: each claim's verdict, estimate, CI and seeds in each cell."""
    lines = [
        "",
        "## Claims x cells",
        "",
        "Each entry: verdict, estimate [95 % CI], seeds, by the rules of `dqnrobot report` "
        "(`dqnrobot report --results <cell folder>` prints their details); the measure is the "
        "probe's where the runs have one.",
        "",
        "| claim | " + " | ".join(f"`{c.name}`" for c in study.cells) + " |",
        "|---|" + "---|" * len(study.cells),
    ]
    for key in CLAIM_KEYS:
        row = []
        for cell in study.cells:
            c = all_claims[cell.name][key]
            if c is None:
                row.append("—")
                continue
            digits = 2 if key in ("C5", "C6", "C7") else 0
            row.append(
                f"**{c.verdict}** {fmt(c.estimate, digits)} {fmt_ci(c.ci, digits)} ({c.seeds})"
            )
        lines.append(f"| {key} | " + " | ".join(row) + " |")
    return [
        *lines,
        "",
        "—: the cell has no finished runs of every method the claim compares, or not the "
        "files the claim reads (C6: `dqnrobot evaluate method-d --track concave` in the cell).",
        "",
    ]


def verdicts_across_cells(
    study: Study, all_claims: dict[str, dict[str, Claim | None]]
) -> dict[str, dict[str, str]]:
    """Per claim, the verdict in each cell that tested it ({claim: {cell name: verdict}}), in the
    study's order of cells; a claim no cell tested maps to an empty dict."""
    return {
        key: {
            cell.name: claim.verdict
            for cell in study.cells
            if (claim := all_claims[cell.name][key]) is not None
        }
        for key in CLAIM_KEYS
    }


def study_verdicts(study: Study, study_out: Path) -> dict[str, dict[str, str]]:
    """Per claim, the verdict in each cell that tested it, from the cells' finished runs: what
    STUDY.md's "One verdict in every cell?" counts (the README's per-world answer quotes it)."""
    return verdicts_across_cells(study, _all_claims(study, study_out))


def _agreement_section(study: Study, all_claims: dict[str, dict[str, Claim | None]]) -> list[str]:
    """Does each claim's verdict hold in every cell? (Issue 35: "does its verdict hold in every
    world?") One row per claim: the verdicts counted over the cells that tested it."""
    if len(study.cells) < 2:
        return []
    lines = [
        "## One verdict in every cell?",
        "",
        "Per claim, the verdicts of the table above counted over the cells that tested it, and "
        "whether every one of them gave the same (—: fewer than two cells tested it).",
        "",
        "| claim | cells that tested it | verdicts | the same in every cell |",
        "|---|---|---|---|",
    ]
    for key, by_cell in verdicts_across_cells(study, all_claims).items():
        verdicts = list(by_cell.values())
        counted = ", ".join(f"{v} {verdicts.count(v)}" for v in dict.fromkeys(verdicts)) or "—"
        same = "—" if len(verdicts) < 2 else "yes" if len(set(verdicts)) == 1 else "no"
        lines.append(f"| {key} | {len(verdicts)} | {counted} | {same} |")
    return [*lines, ""]


def _scores_section(study: Study, study_out: Path) -> list[str]:
    """Each cell's and method's IQM of its per-test score, with its CI, and the plain mean."""
    lines = [
        "## Scores per cell and method",
        "",
        "IQM (interquartile mean over seeds x tests) of each test's score, with a 95 % "
        "bootstrap CI resampling seeds, and the plain mean.",
        "",
        "| cell | method | measure | seeds | IQM [95 % CI] | mean |",
        "|---|---|---|---|---|---|",
    ]
    for cell in study.cells:
        for m, (matrix, measure) in _score_tables(study_out, cell).items():
            lines.append(
                f"| `{cell.name}` | {m} | {measure} | {matrix.shape[0]} | "
                f"{fmt(stats.iqm(matrix))} {fmt_ci(stats.iqm_ci(matrix))} | "
                f"{fmt(float(np.nanmean(matrix)) if matrix.size else float('nan'))} |"
            )
    return lines


def _experiment2_section(study: Study, study_out: Path) -> list[str]:
    """Experiment 2 in every cell (:func:`_generalisation_rows`), or nothing when no cell's nets
    were driven on the test course."""
    gen, any_eval = _generalisation_rows(study, study_out)
    if not any_eval:
        return []
    from dqnrobot.world.track import load_track

    n_starts = len(load_track(TEST_COURSE).test_starts)
    ceiling = 1 - len(reversal_starts(TEST_COURSE)) / n_starts
    return [
        "",
        "## Experiment 2 in every cell",
        "",
        f"The final target network of every seed driven greedily from every test start of the "
        f"{TEST_COURSE} course (`dqnrobot evaluate <method> --track {TEST_COURSE} --results "
        "<cell folder>`, one episode per start), for every method: the collisions, and C6's "
        "statistic and rule applied to the method's nets (the collision-free share, mean "
        "over seeds, 95 % bootstrap CI; the verdict also needs the share of episodes using "
        "both turn actions above 0.5; like C6 it counts every start, the ones only "
        f"reversing survives too, so a net that never reverses reaches at most {ceiling:.2f}). "
        "Where C5 has them (cells with (a)–(d)), the nets "
        f"were driven on the {TRAINING_COURSE} course too: C5's per-seed collision share "
        "from the test starts that need no reversing, mean over seeds.",
        "",
        f"| cell | method | collisions on {TEST_COURSE} | of them from the starts only "
        f"reversing survives ({', '.join(map(str, reversal_starts(TEST_COURSE)))}) | C6: "
        f"collision-free share [95 % CI] (seeds) | by C6's rule | {TRAINING_COURSE}: C5's "
        "collision share [95 % CI] (seeds) |",
        "|---|---|---|---|---|---|---|",
        *gen,
    ]


def _view_section(study: Study, study_out: Path) -> list[str]:
    """What each cell's camera sees (:func:`_view_rows`), or nothing where every cell sees alike."""
    view = _view_rows(study, study_out)
    if not view:
        return []
    return [
        "",
        "## What each camera sees",
        "",
        "The camera frame (RGB, 50 x 30) of each cell's and method's camera at every test "
        f"start of the {' and '.join(VIEW_TRACKS)} courses, before any step; each pixel "
        "counted as the class whose colour is nearest (`dqnrobot.analysis.camera_view`; "
        "black is the walls and the background above them alike). Shares in % of all "
        "pixels of the course's starts; frames without road: starts whose frame has no floor "
        "or line pixel; above the horizon: the rows above the camera's "
        "horizon, black from every pose (part of the wall share); nearest floor: how far "
        "ahead of the body's centre the centre column first sees the floor.",
        "",
        "| cell | method | mount | course | "
        + " | ".join(f"{c} %" for c in CLASSES)
        + " | frames without road | above the horizon % | nearest floor (m) |",
        "|---|---|---|---|" + "---|" * len(CLASSES) + "---|---|---|",
        *view,
    ]


def plot_study(study: Study, study_out: Path) -> list[Path]:
    """Draw ``study_claims`` and ``study_rewards`` (PNG) into ``<study_out>/figures/``."""
    out_dir = study_out / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    all_claims = _all_claims(study, study_out)
    cells = study.cells
    fig = Figure(figsize=(1.6 + 1.5 * len(cells), 0.6 + 0.45 * len(CLAIM_KEYS)), layout="tight")
    ax = fig.add_subplot()
    for j, cell in enumerate(cells):
        for i, key in enumerate(CLAIM_KEYS):
            c = all_claims[cell.name][key]
            verdict = NOT_TESTED if c is None else c.verdict
            ax.add_patch(
                matplotlib.patches.Rectangle(
                    (j, i), 1, 1, color=_VERDICT_COLOURS[verdict], ec="white"
                )
            )
            text = "—" if c is None else fmt(c.estimate, 2 if key in ("C5", "C6", "C7") else 0)
            ax.text(j + 0.5, i + 0.5, text, ha="center", va="center", fontsize=7)
    ax.set_xlim(0, len(cells))
    ax.set_ylim(len(CLAIM_KEYS), 0)
    ax.set_xticks(np.arange(len(cells)) + 0.5, [c.name.replace("_", "\n") for c in cells])
    ax.set_yticks(np.arange(len(CLAIM_KEYS)) + 0.5, CLAIM_KEYS)
    ax.tick_params(axis="x", labelsize=6)
    shown = {c.verdict for cc in all_claims.values() for c in cc.values() if c is not None}
    handles = [
        matplotlib.patches.Patch(color=v, label=k)
        for k, v in _VERDICT_COLOURS.items()
        if k != stats.SAME_RUNS or k in shown
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(f"study {study.name}: verdict per claim and cell (estimate inside)", fontsize=9)
    paths = [out_dir / "study_claims.png"]
    fig.savefig(paths[0], dpi=130)

    methods = study.methods
    fig = Figure(figsize=(3.0 * len(methods), 2.2 * len(cells)), layout="constrained")
    axes = fig.subplots(len(cells), len(methods), squeeze=False, sharex=True, sharey=True)
    for i, cell in enumerate(cells):
        cell_dir = study_out / cell.name
        runs = find_runs(cell_dir, finished=True) if cell_dir.is_dir() else []
        evals = load_evals(runs)
        scores, measure = scores_per_test(runs, evals) if runs else (evals, "")
        for j, m in enumerate(methods):
            ax = axes[i][j]
            if m not in cell.methods:
                ax.text(
                    0.5,
                    0.5,
                    "not in this cell",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    fontsize=7,
                    color="0.4",
                )
            if (evals["method"] == m).any():
                x, values, _ = reward_matrix(evals, m)
                ax.plot(x, np.nanmean(values, axis=0), "-", color="#1f77b4", lw=1.2)
            if measure == "probe" and (scores["method"] == m).any():
                x, values, _ = reward_matrix(scores, m)
                mean, lo, hi = stats.pointwise_mean_ci(values)
                ax.fill_between(x, lo, hi, color="0.3", alpha=0.2, lw=0)
                ax.plot(x, mean, "--", color="0.1", lw=1.2)
            if i == 0:
                ax.set_title(method_label(m), fontsize=8)
            if j == 0:
                ax.set_ylabel(cell.name.replace("_", "\n"), fontsize=6)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=6)
    fig.suptitle(
        "mean test reward per test: solid the paper's one start, dashed the probe (95 % CI)",
        fontsize=9,
    )
    paths.append(out_dir / "study_rewards.png")
    fig.savefig(paths[1], dpi=110)
    return paths


def write_study_report(study: Study, study_out: Path) -> Path:
    """Write ``<study_out>/STUDY.md`` and its figures.

    Args:
        study: the parsed study file.
        study_out: the study's results directory.

    Raises:
        DqnRobotError: when no cell has a run yet.
    """
    study_out = Path(study_out)
    if not any(
        find_runs(study_out / c.name, finished=True)
        for c in study.cells
        if (study_out / c.name).is_dir()
    ):
        raise DqnRobotError(
            f"no finished runs of study {study.name} under {study_out}; train first with "
            f"`dqnrobot study {study.path}`"
        )
    plot_study(study, study_out)
    return atomic_write_text(render_study(study, study_out), study_out / "STUDY.md")
