"""Publishing finished runs (``dqnrobot publish``): the committed form reads back to the same
numbers, the same report and the same evaluation, and counts as finished for the runner."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch
from helpers import files_digest, run_in_process
from protocols import TWO_SHORT_TESTS, as_sets
from typer.testing import CliRunner

from dqnrobot import layout
from dqnrobot.analysis import results as res
from dqnrobot.analysis.report import write_report
from dqnrobot.cli import app
from dqnrobot.config import load_config
from dqnrobot.experiment.evaluate import evaluate_method
from dqnrobot.experiment.files import move_aside
from dqnrobot.experiment.loop import train_seed
from dqnrobot.experiment.publish import publish
from dqnrobot.experiment.saved_state import load_target_network_state

SETS = as_sets(TWO_SHORT_TESTS)  # 2 tests of a few dozen steps, the probe on
_PUBLISHED = (
    "config.json",
    "evals.csv",
    "machines.csv",
    "target.pt",
    "DONE",
    "train.csv.xz",
    "trajectories.csv.xz",
    "probe.csv.xz",
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """method-c, seeds 0 and 1, evaluated on the figure 8 (in this process: no pool to start)."""
    out = tmp_path_factory.mktemp("trained")
    config = load_config("method-c", None, TWO_SHORT_TESTS)
    for seed in (0, 1):
        train_seed(config, seed, layout.run_dir(out, "method-c", seed), method="method-c")
    evaluate_method("method-c", track="figure8", results=out)
    return out


def _tables(results: Path) -> dict[str, pd.DataFrame]:
    runs = layout.find_runs(results)
    return {
        "evals": res.load_evals(runs),
        "train": res.load_train(runs),
        "trajectories": res.load_trajectories(runs),
        "probe": res.load_probe(runs),
        "eval": res.load_eval(results, "method-c", "figure8"),
        "eval_traj": res.load_eval_trajectories(results, "method-c", "figure8"),
    }


def test_a_published_run_reads_back_to_the_same_numbers_and_report(
    trained: Path, tmp_path: Path
) -> None:
    plain = tmp_path / "plain"
    shutil.copytree(trained, plain)
    before = _tables(plain)
    report_before = write_report(plain).read_text()

    done = publish(plain)

    rdir = plain / "method-c" / "seed-0"
    assert done.runs == [plain / "method-c" / "seed-0", plain / "method-c" / "seed-1"]
    for name in ("train.csv", "trajectories.csv", "probe.csv"):
        assert not (rdir / name).exists() and (rdir / f"{name}.xz").is_file()
    assert not (plain / "method-c" / "eval-figure8-trajectories.csv").exists()
    assert (plain / "method-c" / "eval-figure8-trajectories.csv.xz").is_file()
    # The small files stay plain and readable.
    assert (rdir / "evals.csv").is_file() and (plain / "method-c" / "eval-figure8.csv").is_file()
    # The files to commit: none of the checkpoint or the float32 networks.
    names = {p.name for p in done.files}
    assert {"config.json", "evals.csv", "target.pt", "DONE", "train.csv.xz", "REPORT.md"} <= names
    assert not names & {"checkpoint.pt", "model.pt"}

    after = _tables(plain)
    for key, table in before.items():
        pd.testing.assert_frame_equal(table, after[key], check_exact=True)
    assert write_report(plain).read_text() == report_before


def test_trajectories_keep_a_tenth_of_a_millimetre(trained: Path) -> None:
    traj = pd.read_csv(trained / "method-c" / "seed-0" / "trajectories.csv", dtype=str)
    for col in ("x", "y", "heading", "min_sensor"):
        decimals = traj[col].str.partition(".")[2].str.len()
        assert decimals.max() <= layout.TRAJECTORY_DECIMALS
        assert decimals.max() >= layout.TRAJECTORY_DECIMALS - 1  # rounded, not truncated to less


def test_logs_keep_float32_digits_and_milliseconds(trained: Path) -> None:
    """Q-values and mean losses are written with the digits of a float32, not of a float64 (where
    the last 8 are noise), and a train log's wall times to the millisecond."""
    rdir = trained / "method-c" / "seed-0"
    train = pd.read_csv(rdir / "train.csv", dtype=str)
    evaluated = pd.read_csv(trained / "method-c" / "eval-figure8-trajectories.csv", dtype=str)
    columns = [
        train["mean_loss"],
        train["mean_max_q"],
        *(pd.read_csv(rdir / "trajectories.csv", dtype=str)[q] for q in layout.Q_COLUMNS),
        *(evaluated[q] for q in layout.Q_COLUMNS),
    ]
    for col in columns:
        values = col.dropna()
        assert len(values) > 0
        # each is already the shortest decimal of its float32: writing it again changes nothing
        assert all(float(v) == layout.as_float32(float(v)) for v in values), col.name
        assert values.str.lstrip("-").str.replace(".", "").str.strip("0").str.len().max() <= 9
    assert train["wall_time"].str.partition(".")[2].str.len().max() <= layout.WALL_TIME_DECIMALS
    assert (train["wall_time"].astype(float) > 0).all()


def test_the_published_network_is_the_final_target_in_bfloat16(trained: Path) -> None:
    rdir = trained / "method-c" / "seed-0"
    raw = torch.load(rdir / "target.pt", weights_only=True)
    full = torch.load(rdir / "model.pt", weights_only=True)["target"]
    assert set(raw) == set(full)
    for k, v in raw.items():
        assert v.dtype == torch.bfloat16
        assert torch.equal(v, full[k].bfloat16())
    # weights only, deflated: well under half the float32 tensors' bytes
    fp32_bytes = sum(t.numel() * 4 for t in full.values())
    assert (rdir / "target.pt").stat().st_size < 0.5 * fp32_bytes


def test_a_published_run_is_skipped_as_finished_and_evaluates_the_same(
    trained: Path, tmp_path: Path
) -> None:
    out = tmp_path / "published"
    shutil.copytree(trained, out)
    publish(out)
    for rdir in out.glob("method-c/seed-*"):
        for name in ("checkpoint.pt", "model.pt"):  # what a fresh clone lacks
            (rdir / name).unlink()
    before = files_digest(out)
    r = run_in_process(out, "method-c", "--seeds", "2", sets=SETS)
    assert r.exit_code == 0, r.output
    assert r.output.count("finished") == 2 and "skipped" in r.output
    assert files_digest(out) == before
    old = pd.read_csv(out / "method-c" / "eval-figure8.csv")
    r = CliRunner().invoke(
        app, ["evaluate", "method-c", "--track", "figure8", "--results", str(out)]
    )
    assert r.exit_code == 0, r.output
    pd.testing.assert_frame_equal(pd.read_csv(out / "method-c" / "eval-figure8.csv"), old)
    # The new plain trajectories replace the published twin: one copy, the new one.
    assert (out / "method-c" / "eval-figure8-trajectories.csv").is_file()
    assert not (out / "method-c" / "eval-figure8-trajectories.csv.xz").exists()


def test_a_linked_run_is_published_where_it_lives_skipped_and_moved_aside_alone(
    trained: Path, tmp_path: Path
) -> None:
    # A study cell whose run is another cell's, config for config (scripts/studies.sh).
    shutil.copytree(trained, tmp_path / "base")
    run = tmp_path / "base" / "method-c" / "seed-0"
    link = tmp_path / "cell" / "method-c" / "seed-0"
    link.parent.mkdir(parents=True)
    link.symlink_to(Path("..", "..", "base", "method-c", "seed-0"))
    done = publish(tmp_path / "cell")
    assert done.links == [link] and done.runs == [] and done.unfinished == []
    assert (run / "train.csv.xz").is_file() and not (run / "train.csv").exists()
    # git adds the link itself and the run's files where they live, never a path through it
    assert done.files[0] == link
    assert set(done.files[1:]) == {run / n for n in _PUBLISHED}
    before = files_digest(tmp_path / "base")
    r = run_in_process(tmp_path / "cell", "method-c", "--seeds", "1", sets=SETS)
    assert r.exit_code == 0, r.output
    assert "seed 0: finished" in r.output and "skipped" in r.output
    # --force moves the link aside, not the run it points at
    moved = move_aside(link)
    assert moved.is_symlink() and not link.exists()
    assert files_digest(tmp_path / "base") == before


def test_a_study_publishes_the_test_run_steps_of_method_d_only(
    trained: Path, tmp_path: Path
) -> None:
    # No study report reads another method's trajectories.csv (C7 reads (d)'s): 0.1 MB a run
    from dqnrobot.analysis.experiment2 import ANALYSED_METHOD
    from dqnrobot.experiment.publish import STUDY_TRAJECTORY_METHODS

    assert STUDY_TRAJECTORY_METHODS == (ANALYSED_METHOD,)
    study = tmp_path / "study"
    (study / "cell").mkdir(parents=True)
    (study / "study.toml").write_text('protocol = "paper"\n')
    for method in ("method-c", "method-d"):
        shutil.copytree(trained / "method-c" / "seed-0", study / "cell" / method / "seed-0")
    done = publish(study)
    listed = {p.relative_to(study).as_posix() for p in done.files}
    assert "cell/method-d/seed-0/trajectories.csv.xz" in listed
    assert "cell/method-c/seed-0/trajectories.csv.xz" not in listed
    assert "cell/method-c/seed-0/train.csv.xz" in listed
    # not listed, but kept on disk in published form
    assert (study / "cell" / "method-c" / "seed-0" / "trajectories.csv.xz").is_file()
    # the same run outside a study publishes every log
    shutil.copytree(trained, tmp_path / "plain")
    plain = publish(tmp_path / "plain")
    assert tmp_path / "plain" / "method-c" / "seed-0" / "trajectories.csv.xz" in plain.files


def test_unfinished_runs_are_left_alone_and_old_runs_get_their_target(
    trained: Path, tmp_path: Path
) -> None:
    out = tmp_path / "mixed"
    shutil.copytree(trained, out)
    unfinished = out / "method-c" / "seed-1"
    (unfinished / "DONE").unlink()
    kept = files_digest(unfinished)
    old = out / "method-c" / "seed-0"
    (old / "target.pt").unlink()  # a run made before target.pt existed
    done = publish(out)
    assert done.runs == [old] and done.unfinished == [unfinished]
    assert files_digest(unfinished) == kept
    want = torch.load(old / "model.pt", weights_only=True)["target"]
    got = load_target_network_state(old / "target.pt")
    for k, v in got.items():
        assert torch.equal(v, want[k].bfloat16().float())


def test_publish_of_a_missing_folder_is_one_error_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["publish", str(tmp_path / "nowhere")])
    assert r.exit_code == 2
    assert r.stderr.strip() == f"error: results directory not found: {tmp_path / 'nowhere'}"
