"""Bad input through the real CLI: one "error:" line on stderr, a non-zero exit, and a results
directory left byte for byte as it was."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from helpers import RING, run_in_process, study_in_process, tree_digest

# The broken variants of RING (a small valid course), each failing for one reason.
OPEN_RING = RING.replace("  { straight = 1.4 }, { arc = 90, radius = 0.4 },\n]", "]")
OFF_ROAD_START = RING.replace("position = [1.5, 0.4]", "position = [1.5, 1.5]")


@pytest.fixture
def results(tmp_path: Path) -> Path:
    """A results directory that already holds something (a finished run and a stray file)."""
    root = tmp_path / "results"
    run = root / "method-d" / "seed-0"
    run.mkdir(parents=True)
    (run / "config.json").write_text('{"method": "method-d"}\n')
    (run / "DONE").write_text("earlier\n")
    (root / "README.md").write_text("# results\n")
    return root


def _files(tmp_path: Path) -> dict[str, Path]:
    files = {
        "bad.toml": 'extends = "paper"\ncamera = \n',
        "open.toml": OPEN_RING,
        "offroad.toml": OFF_ROAD_START,
        "ring.toml": RING,
    }
    paths = {}
    for name, text in files.items():
        paths[name] = tmp_path / name
        paths[name].write_text(text)
    return paths


# (case id, arguments after `run`, a fragment the error line must contain)
CASES = [
    ("unknown-method", ["method-z"], "known: method-a, method-b, method-c, method-d"),
    ("malformed-toml", ["{bad.toml}"], "malformed TOML"),
    ("unknown-key", ["method-d", "--set", "epsilom=0.1"], "did you mean 'epsilon'"),
    ("wrong-type", ["method-d", "--set", "warmup_steps=many"], "warmup_steps must be int"),
    ("wrong-type-bool", ["method-d", "--set", "profit_sharing=3"], "profit_sharing must be bool"),
    ("ps-alpha-high", ["method-d", "--set", "ps_alpha=1.5"], "ps_alpha"),
    ("ps-alpha-zero", ["method-d", "--set", "ps_alpha=0"], "must be in (0, 1)"),
    ("ps-k-zero", ["method-d", "--set", "ps_k=0"], "ps_k = 0 is out of range"),
    ("negative-steps", ["method-d", "--set", "warmup_steps=-5"], "warmup_steps = -5"),
    ("negative-interval", ["method-d", "--set", "test_interval=-1"], "test_interval"),
    ("reuse-threshold", ["method-c", "--set", "reuse_threshold=1.5"], "must be in [0, 1]"),
    ("zero-seeds", ["method-d", "--seeds", "0"], "--seeds must be >= 1"),
    ("negative-seed", ["method-d", "--seed", "-1"], "--seed must be >= 0"),
    ("zero-jobs", ["method-d", "--jobs", "0"], "--jobs must be >= 1"),
    ("bad-backend", ["method-d", "--backend", "slurm"], "--backend must be"),
    (
        "batch-over-warmup",
        ["method-d", "--set", "warmup_steps=16", "--set", "batch_size=32"],
        "must not exceed warmup_steps",
    ),
    ("bad-choice", ["method-d", "--set", "camera=side"], "choose one of body, nobody"),
    ("road-not-closed", ["method-d", "--set", "track='{open.toml}'"], "does not close"),
    ("start-off-road", ["method-d", "--set", "track='{offroad.toml}'"], "off the road"),
    ("missing-course", ["method-d", "--set", "track='{missing.toml}'"], "course file not found"),
    # issue 38: numbers no config can hold, counts that would not fit
    ("nan-value", ["method-d", "--set", "learning_rate=nan"], "learning_rate = nan is not a"),
    ("inf-value", ["method-d", "--set", "ps_reward=-inf"], "ps_reward = -inf is not a finite"),
    (
        "beyond-64-bits",
        ["method-d", "--set", "ps_k=99999999999999999999"],
        "ps_k = 1e+20 does not fit a 64-bit integer",
    ),
    ("too-many-seeds", ["method-d", "--seeds", "100000000000"], "--seeds must be at most 10,000"),
    ("seed-beyond-32-bits", ["method-d", "--seed", "4294967296"], "seeds must be in 0..4294967295"),
]
if not torch.cuda.is_available():
    CASES.append(("cuda-without-gpu", ["method-d", "--set", "device=cuda"], "no CUDA GPU"))


@pytest.mark.parametrize(("args", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_error_line_and_writes_nothing(
    tmp_path: Path, results: Path, args: list[str], fragment: str
) -> None:
    paths = {**_files(tmp_path), "missing.toml": tmp_path / "missing.toml"}
    for name, path in paths.items():
        args = [a.replace("{" + name + "}", str(path)) for a in args]
    before = tree_digest(results)

    r = run_in_process(results, *args)

    lines = r.stderr.splitlines()
    assert r.exit_code != 0, r.stderr
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: "), lines
    assert fragment in lines[0]
    assert r.stdout == ""
    assert tree_digest(results) == before


def test_the_valid_course_behind_the_broken_ones_loads(tmp_path: Path) -> None:
    """The broken course files differ from this one by one defect each."""
    from dqnrobot.world.track import load_track

    track = load_track(_files(tmp_path)["ring.toml"])
    assert len(track.train_starts) == 2
    assert len(track.test_starts) == 4


def test_ray_backend_without_ray_installed_says_how_to_get_it(
    results: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` sees where it is missing
    before = tree_digest(results)
    r = run_in_process(results, "method-d", "--backend", "ray")
    assert r.exit_code == 2
    assert r.stderr == "error: the ray backend needs ray: pip install 'dqnrobot[ray]'\n"
    assert tree_digest(results) == before


# (case id, study file text, a fragment of its error line)
STUDY_CASES = [
    ("too-many-seeds", "seeds = 100000\n", "'seeds' = 1e+05; at most 10,000"),
    (
        "too-many-cells",
        "".join(
            f"[factors.f{i}]\n" + "".join(f"l{j} = {{}}\n" for j in range(11)) for i in range(4)
        ),
        "the factors make 14,641 cells; at most 10,000",
    ),
    ("cell-name-too-long", f"[factors.f]\n{'l' * 300} = {{}}\n", "a folder name of 302 bytes"),
]


@pytest.mark.parametrize(
    ("text", "fragment"), [c[1:] for c in STUDY_CASES], ids=[c[0] for c in STUDY_CASES]
)
def test_a_study_too_large_is_one_error_line_and_writes_nothing(
    tmp_path: Path, results: Path, text: str, fragment: str
) -> None:
    file = tmp_path / "big.toml"
    factors = "" if "[factors." in text else "[factors.g]\na = {}\n"
    file.write_text(f'methods = ["method-b"]\n{text}{factors}')
    before = tree_digest(results)
    r = study_in_process(file, results)
    assert r.exit_code == 2, r.output
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
    assert fragment in r.stderr
    assert tree_digest(results) == before
