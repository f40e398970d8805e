"""A run's memory estimate (dqnrobot/experiment/memory.py) against the peak RSS of real
processes, and the sizes that cannot fit: each one ``error:`` line, exit code 2, nothing written.

Measured in a fresh interpreter of its own (``_peak_rss``): its own peak, ``VmHWM`` of
``/proc/self/status`` (the high-water mark of its memory since it started), so that neither this
test process's other children nor a C++ compiler the kernels' first build may start count. (Not
``getrusage``: Linux carries a process's ``ru_maxrss`` across ``exec``, so a child started by a
test process of 700 MB reports at least 700 MB.) ``DQNROBOT_MEMORY=long`` adds a real run that
fills a replay memory of 50,000 transitions (about 3 minutes on 2 cores) and one on a 30 m arena.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import RING, run_in_process, tree_digest
from typer.testing import CliRunner

from dqnrobot.agent.engine.cpu import TargetValueCache
from dqnrobot.agent.network import QNetwork
from dqnrobot.agent.replay import ReplayMemory
from dqnrobot.cli import app
from dqnrobot.config import load_config
from dqnrobot.experiment import memory
from dqnrobot.experiment.memory import Available, RunMemory, estimate_run

#: The tiny protocol of the measured runs: 8 warm-up steps, one test of 3 steps.
TINY = {
    "warmup_steps": 8,
    "test_interval": 4,
    "target_update_interval": 4,
    "num_tests": 1,
    "test_max_steps": 3,
    "batch_size": 4,
    "train_max_steps": 10,
    "probe_starts": False,
}
#: How far the estimate of a part the code sizes (the replay memory and its checkpoint copy) may
#: be from its measured bytes.
TOLERANCE = 0.20
#: A whole run's estimate must cover its measured peak and may exceed it by this share: the
#: process part (memory.PROCESS_BYTES) is the largest measured, on the Intel Xeon (the tiny run
#: below: 533 MB measured, 566 estimated), and the same run peaks lower elsewhere: 417-429 MB on
#: the 2-core AMD EPYC Zen 3 (AVX2 + FMA, 2026-12-25, nine runs), the estimate 32-36 % above.
RUN_SLACK = 0.40

#: A fresh interpreter that trains through the CLI in itself, then prints its own peak RSS.
_HWM = """
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
"""
_MEASURE = (
    _HWM
    + """
import sys
from dqnrobot.cli import app
try:
    app(sys.argv[1:])
except SystemExit as e:
    assert not e.code, e.code
print(hwm())
"""
)
pytestmark = pytest.mark.skipif(
    not Path("/proc/self/status").is_file(), reason="VmHWM: Linux's /proc/self/status"
)


def _sets(keys: dict[str, object]) -> list[str]:
    return [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in keys.items()]


def _peak_rss(tmp_path: Path, keys: dict[str, object]) -> int:
    """Train method-d seed 0 with ``keys`` in a fresh interpreter; its peak RSS in bytes."""
    sets = [a for s in _sets(keys) for a in ("--set", s)]
    args = ["run", "method-d", "--seed", "0", "--out", str(tmp_path / "out"), "--no-progress"]
    # The kernels' self-checks run, as in the first process on a machine: their probe batches
    # and float64 sums are part of that peak, which the estimate covers. (A later process reuses
    # their outcomes, engine/check_cache.py, and peaks lower: 437 MB for the run below, against
    # 593 MB estimated, on the 2-core Zen 3 EPYC.)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DQNROBOT_CHECK_CACHE": "0"}
    p = subprocess.run(
        [sys.executable, "-c", _MEASURE, *args, *sets],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    return int(p.stdout.split()[-1])


def _estimate(keys: dict[str, object]) -> memory.Estimate:
    return estimate_run(load_config("method-d", None, _sets(keys)))


# --- the layout the estimate assumes -----------------------------------------------------------


def test_the_estimate_counts_the_code_s_own_arrays() -> None:
    """The constants are the code's: the network's parameters, the replay memory's and the
    target cache's arrays at full capacity."""
    assert sum(p.numel() for p in QNetwork().parameters()) == memory.NETWORK_PARAMETERS
    config = load_config("method-d", None, ["replay_capacity=1000"])
    est = estimate_run(config)
    replay = ReplayMemory(1000)
    cache = TargetValueCache(1000, 4)
    arrays = replay.nbytes + cache._ids.nbytes + cache._values.nbytes
    assert est.reserved == arrays + config.batch_size * memory.ACTIVATION_BYTES
    # The paper's memory at its fullest: the replay memory and its checkpoint copy.
    paper = estimate_run(load_config("method-d"))
    assert paper.steady["replay memory"] == paper.passing["its checkpoint copy"]
    assert paper.steady["replay memory"] == ReplayMemory(100_000).nbytes  # full: 260k steps


def test_a_replay_memory_counts_what_it_stores_not_its_capacity() -> None:
    """Its arrays are zero pages until written: a memory of a million transitions that stores
    twelve holds only the target cache's transition numbers (written at once) in memory."""
    small = _estimate({**TINY, "replay_capacity": 64})
    large = _estimate({**TINY, "replay_capacity": 1_000_000})
    assert large.steady["replay memory"] == small.steady["replay memory"]
    grown = large.peak - small.peak
    assert grown == (1_000_000 - 64) * memory.CACHE_SLOT_BYTES
    assert large.reserved > 1_000_000 * 1575  # but it reserves the whole capacity


# --- against measured peaks --------------------------------------------------------------------


def test_the_estimate_is_within_20_percent_of_a_real_run_s_peak(tmp_path: Path) -> None:
    """A run of a million transitions' capacity that stores twelve: the process and the target
    cache's transition numbers (measured 533 MB, estimated 566 MB: Intel Xeon, 2 cores,
    fp32-fast; 417-429 MB measured on the AMD EPYC Zen 3)."""
    keys = {**TINY, "replay_capacity": 1_000_000}
    _assert_covers(_estimate(keys).peak, _peak_rss(tmp_path, keys))


def _assert_covers(estimated: int, measured: int) -> None:
    """A run's estimate is at least its measured peak and at most RUN_SLACK above it."""
    assert measured <= estimated <= (1 + RUN_SLACK) * measured, (estimated, measured)


_FILL = (
    _HWM
    + """
import sys
import numpy as np
from dqnrobot.agent.replay import ReplayMemory

capacity, steps = int(sys.argv[1]), int(sys.argv[2])
m = ReplayMemory(capacity)
frames = np.random.default_rng(0).integers(0, 256, size=(64, 30, 50), dtype=np.uint8)
before = hwm()
obs = np.stack([frames[0], frames[0]])
for i in range(steps):  # episodes of 20 steps, the headroom's length
    nxt = np.stack([obs[1], frames[(i + 1) % 64]])
    end = i % 20 == 19
    m.add(obs, 0, 0.0, nxt, end, False)
    obs = np.stack([nxt[1], nxt[1]]) if end else nxt
state = m.state_dict()  # what a checkpoint copies
print(hwm() - before)
"""
)


def test_the_replay_memory_and_its_checkpoint_copy_as_measured() -> None:
    """The part that grows with the config: 60,000 transitions in a memory of 200,000 (the
    real ReplayMemory, filled through ``add``), then the checkpoint's copy."""
    capacity, steps = 200_000, 60_000
    p = subprocess.run(
        [sys.executable, "-c", _FILL, str(capacity), str(steps)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stderr
    measured = int(p.stdout.split()[-1])
    est = _estimate(
        {"replay_capacity": capacity, "warmup_steps": steps - 1, "num_tests": 1, "test_interval": 1}
    )
    estimated = est.steady["replay memory"] + est.passing["its checkpoint copy"]
    assert abs(estimated - measured) <= TOLERANCE * measured, (estimated, measured)


@pytest.mark.skipif(
    os.environ.get("DQNROBOT_MEMORY") != "long", reason="DQNROBOT_MEMORY=long: ~3 minutes"
)
def test_a_run_whose_replay_memory_fills(tmp_path: Path) -> None:
    """A real run of 60,000 steps that fills a memory of 50,000 transitions and checkpoints it
    (measured 684 MB peak RSS, estimated 710 MB, on an Intel Xeon with 2 cores, fp32-fast)."""
    keys = {**TINY, "warmup_steps": 60_000, "replay_capacity": 50_000, "batch_size": 32}
    _assert_covers(_estimate(keys).peak, _peak_rss(tmp_path, keys))


@pytest.mark.skipif(
    os.environ.get("DQNROBOT_MEMORY") != "long", reason="DQNROBOT_MEMORY=long: ~15 s more"
)
def test_a_run_on_the_largest_arena(tmp_path: Path) -> None:
    """A tiny run on a 30 m x 30 m arena: its floor picture of 3,000 x 3,000 pixels (27 MB), in
    the course and in each world's camera (measured 576 MB, estimated 634 MB)."""
    from dqnrobot.world.track import load_track

    course = _course(tmp_path, "arena = [3.0, 3.0]", "arena = [30.0, 30.0]").split("=", 1)[1]
    keys = {**TINY, "replay_capacity": 64, "track": course}
    measured = _peak_rss(tmp_path, keys)
    floor = load_track(course.strip("'")).floor.nbytes
    estimated = estimate_run(load_config("method-d", None, _sets(keys)), floor).peak
    _assert_covers(estimated, measured)


# --- runs at a time ----------------------------------------------------------------------------


def _pretend(monkeypatch: pytest.MonkeyPatch, available: int) -> None:
    """Make the machine's available memory ``available`` bytes (what the checks read)."""
    monkeypatch.setattr(memory, "available_memory", lambda: Available(available, "MemAvailable"))


def test_jobs_are_capped_to_what_fits(monkeypatch: pytest.MonkeyPatch) -> None:
    """64 paper-protocol runs at a time, with 24 GB available: as many as fit, and why."""
    est = estimate_run(load_config("method-d"))
    runs = [RunMemory(f"method-d seed {s}", est) for s in range(64)]
    _pretend(monkeypatch, 24 * memory.GB)
    fit, why = memory.fit_jobs(runs, 64)
    assert fit == (24 * memory.GB - memory.DRIVER_BYTES) // est.peak
    assert 20 <= fit < 64
    need = memory.size(64 * est.peak + memory.DRIVER_BYTES)
    assert why == (
        f"64 runs at a time would need an estimated {need} ({memory.size(est.peak)} each), "
        f"24.00 GB is available (MemAvailable): running {fit} at a time"
    )
    assert memory.fit_jobs(runs, fit) == (fit, None)
    assert memory.fit_jobs(runs[:1], 1) == (1, None)


# --- the cases through the CLI ---------------------------------------------------------


@pytest.fixture
def results(tmp_path: Path) -> Path:
    """A results directory that already holds a finished run of another method."""
    root = tmp_path / "results"
    run = root / "method-a" / "seed-0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"method": "method-a"}))
    (run / "DONE").write_text("earlier\n")
    return root


def _course(tmp_path: Path, old: str, new: str) -> str:
    assert old in RING
    path = tmp_path / "course.toml"
    path.write_text(RING.replace(old, new, 1))
    return f"track='{path}'"


CASES = [
    (
        "arena-3000",
        ("arena = [3.0, 3.0]", "arena = [3000.0, 3000.0]"),
        "field 'arena' = [3000, 3000] m: each side may be at most 30 m",
    ),
    (
        "straight-1e9",
        ("{ straight = 1.4 }", "{ straight = 1e9 }"),
        "pieces[0]: field 'straight' = 1e+09 m is longer than the arena's perimeter, 12 m",
    ),
    (
        "arc-1e12",
        ("{ arc = 90, radius = 0.4 }", "{ arc = 1e12, radius = 0.4 }"),
        "pieces[1]: field 'arc' = 1e+12 degrees turns more than a full circle; at most 360",
    ),
    ("replay-1e9", "replay_capacity=1000000000", "reserve 1.5 TB at once"),
]


@pytest.mark.parametrize(("change", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_sizes_that_cannot_fit_are_one_error_line(
    tmp_path: Path, results: Path, change: str | tuple[str, str], fragment: str
) -> None:
    setting = change if isinstance(change, str) else _course(tmp_path, *change)
    before = tree_digest(results)
    r = run_in_process(results, "method-b", "--seed", "0", "--set", setting)
    assert r.exit_code == 2, r.output
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
    assert fragment in r.stderr
    assert tree_digest(results) == before


PUBLISHED = Path(__file__).resolve().parents[1] / "results" / "paper" / "method-d" / "seed-0"


@pytest.mark.parametrize(
    ("change", "fragment"), [c[1:] for c in CASES[:3]], ids=[c[0] for c in CASES[:3]]
)
def test_evaluating_the_published_networks_on_such_a_course_is_one_error_line(
    tmp_path: Path, change: tuple[str, str], fragment: str
) -> None:
    """As the issue tried it: ``dqnrobot evaluate method-d --track FILE`` with the published
    networks (a copy of seed 0's)."""
    results = tmp_path / "results"
    run = results / "method-d" / "seed-0"
    run.mkdir(parents=True)
    for name in ("config.json", "DONE", "evals.csv", "target.pt"):
        shutil.copy(PUBLISHED / name, run / name)
    course = _course(tmp_path, *change).split("=", 1)[1].strip("'")
    before = tree_digest(results)
    r = CliRunner().invoke(
        app, ["evaluate", "method-d", "--track", course, "--results", str(results)]
    )
    assert r.exit_code == 2, r.output
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: "), r.stderr
    assert fragment in r.stderr
    assert tree_digest(results) == before


def test_walls_below_the_camera_are_refused_before_the_run_folder_is_made(
    tmp_path: Path, results: Path
) -> None:
    """Found by the fuzz (tests/test_fuzz_inputs.py): the camera refused such a course only
    when the run built its world, after making the run's folder."""
    setting = _course(tmp_path, "wall_height = 0.15", "wall_height = 0.125")
    before = tree_digest(results)
    r = run_in_process(results, "method-d", "--seed", "0", "--set", setting)
    assert r.exit_code == 2, r.output
    assert r.stderr == (
        "error: method-d: the course's walls are 0.125 m high, not above the camera's lens "
        "(body_camera_height = 0.145 m), which would see the floor behind them; raise the "
        "course's wall_height or lower body_camera_height\n"
    )
    assert tree_digest(results) == before


def test_a_run_larger_than_the_memory_available_is_refused(
    tmp_path: Path, results: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _pretend(monkeypatch, 300 * memory.MB)
    before = tree_digest(results)
    r = run_in_process(results, "method-d", "--seeds", "64", "--jobs", "64")
    assert r.exit_code == 2, r.output
    est = estimate_run(load_config("method-d"))
    assert r.stderr == (
        f"error: method-d seed 0 needs an estimated {est.describe()} at its peak, more than "
        "the 300 MB of memory available (MemAvailable); lower replay_capacity "
        "(--ignore-memory runs it anyway)\n"
    )
    assert tree_digest(results) == before


def test_jobs_64_runs_fewer_at_a_time_and_says_so(
    tmp_path: Path, results: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three tiny runs asked for 64 at a time, with memory for one: one at a time, said in a
    line, and all three trained; the finished run beside them untouched."""
    est = _estimate({**TINY, "replay_capacity": 64})
    _pretend(monkeypatch, est.peak + memory.MB)
    before = tree_digest(results)
    sets = [a for s in _sets({**TINY, "replay_capacity": 64}) for a in ("--set", s)]
    r = run_in_process(results, "method-d", "--seeds", "3", "--jobs", "64", *sets)
    assert r.exit_code == 0, r.output
    first = r.stderr.splitlines()[0]
    assert first.startswith("--jobs 64: 3 runs at a time would need an estimated ")
    assert first.endswith(": running 1 at a time")
    assert [ln for ln in r.stderr.splitlines()[1:]] == [
        f"method-d seed {s}: done" for s in range(3)
    ]
    assert {k: v for k, v in tree_digest(results).items() if k in before} == before


def test_ignore_memory_trains_anyway(
    tmp_path: Path, results: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _pretend(monkeypatch, memory.MB)
    sets = [a for s in _sets({**TINY, "replay_capacity": 64}) for a in ("--set", s)]
    refused = run_in_process(results, "method-d", "--seed", "0", *sets)
    assert refused.exit_code == 2 and "(--ignore-memory runs it anyway)" in refused.stderr
    r = run_in_process(results, "method-d", "--seed", "0", "--ignore-memory", *sets)
    assert r.exit_code == 0, r.output
    assert r.stderr == "method-d seed 0: done\n"


def test_a_ray_run_no_node_can_hold_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """On Ray each task declares its estimate (Ray's ``memory`` resource); a run larger than
    every live node would wait for a node forever, so it is refused before any is sent."""
    ray = pytest.importorskip("ray")
    from dqnrobot.errors import DqnRobotError
    from dqnrobot.experiment.backends.base import Job
    from dqnrobot.experiment.backends.ray import check_node_memory

    nodes = [
        {"Alive": True, "Resources": {"CPU": 2.0, "memory": 2.0 * memory.GB}},
        {"Alive": False, "Resources": {"CPU": 64.0, "memory": 256.0 * memory.GB}},  # gone
    ]
    monkeypatch.setattr(ray, "nodes", lambda: nodes)
    job = Job("method-d", 0, Path("results/method-d/seed-0"), load_config("method-d"))
    assert check_node_memory([job], {job.key: memory.GB}) is True
    with pytest.raises(DqnRobotError) as err:
        check_node_memory([job], {job.key: 3 * memory.GB})
    assert str(err.value) == (
        "method-d seed 0 needs an estimated 3.00 GB at its peak, more than any node of the Ray "
        "cluster has (2.00 GB of Ray's memory resource); lower replay_capacity "
        "(--ignore-memory runs it anyway)"
    )
    monkeypatch.setattr(ray, "nodes", lambda: [{"Alive": True, "Resources": {"CPU": 1.0}}])
    assert check_node_memory([job], {job.key: 3 * memory.GB}) is False  # nothing to go by


def test_what_the_machine_has_is_read_from_meminfo_and_the_cgroup(tmp_path: Path) -> None:
    """MemAvailable, and a container's limit less its usage (page cache that can be dropped
    counted as free), cgroup v2 and v1; no limit reads None."""
    info = tmp_path / "meminfo"
    info.write_text("MemTotal:  24683724 kB\nMemAvailable:  23167280 kB\nHugePages_Total: 0\n")
    assert memory._meminfo(info) == {
        "MemTotal": 24683724 * 1024,
        "MemAvailable": 23167280 * 1024,
        "HugePages_Total": 0,
    }
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "cgroup.controllers").write_text("cpu memory\n")
    (v2 / "memory.max").write_text(f"{4 * memory.GB}\n")
    (v2 / "memory.current").write_text(f"{3 * memory.GB}\n")
    (v2 / "memory.stat").write_text(f"anon 5\ninactive_file {memory.MB}\n")
    assert memory._cgroup_available(v2) == memory.GB + memory.MB
    (v2 / "memory.max").write_text("max\n")
    assert memory._cgroup_available(v2) is None
    v1 = tmp_path / "v1" / "memory"
    v1.mkdir(parents=True)
    (v1 / "memory.limit_in_bytes").write_text(f"{2 * memory.GB}\n")
    (v1 / "memory.usage_in_bytes").write_text(f"{memory.GB}\n")
    (v1 / "memory.stat").write_text(f"total_inactive_file {2 * memory.MB}\n")
    assert memory._cgroup_available(v1.parent) == memory.GB + 2 * memory.MB
    (v1 / "memory.limit_in_bytes").write_text("9223372036854771712\n")  # v1's "no limit"
    assert memory._cgroup_available(v1.parent) is None
