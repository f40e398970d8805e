"""`dqnrobot bench train`: how fast the learner, the env and a whole training step are, and how much
memory a run with a full replay memory takes.

Every number is measured in this one run. The yardstick is :class:`BaselineUpdate`, a plain fp32
eager DQN update of the paper's network written here, independently of ``dqnrobot.agent``;
``update_speedup`` is its time over the project's own ``DQNLearner.update`` on the same batches,
each in its own process (the baseline's a plain script's, the project's with the allocator set as
training sets it), timed in alternating rounds so that the load of other processes on this shared
machine hits both alike. ``update_speedup_same_allocator`` compares with the baseline under the
project's allocator setting too. The env and the end-to-end loop are measured in this process;
peak RSS gets a fresh subprocess so that the other measurements do not inflate it. Times are CPU
seconds of the measuring process (``time.process_time``): on a busy machine wall time also counts
the moments another process had the core, CPU time does not; wall-clock medians are in the JSON.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dqnrobot.config import Config, experiments_dir, load_config

#: Torch threads of every measurement: one, as each of the two jobs of `dqnrobot run` on a
#: 2-core machine gets (experiment/backends/base.py, threads_per_job).
THREADS = 1
#: Transitions in the memory of the peak-RSS run (the paper's replay memory).
FULL_MEMORY = 100_000


class BaselineUpdate:
    """The yardstick: a plain fp32, eager, contiguous-NCHW DQN update of the paper's network
    (conv 32@8x8 -> ReLU -> 2x2 max-pool -> conv 32@8x8 -> ReLU -> 2x2 max-pool -> FC 256 -> 4),
    written without any of the project's code so that a change there cannot move the yardstick.

    Args:
        config: gives gamma and the RMSProp constants (the same the learner uses).
        seed: seeds the initial weights.
    """

    def __init__(self, config: Config, seed: int = 0) -> None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.online = nn.Sequential(
                nn.Conv2d(2, 32, 8),
                nn.ReLU(),
                nn.MaxPool2d(2),
                nn.Conv2d(32, 32, 8),
                nn.ReLU(),
                nn.MaxPool2d(2),
                nn.Flatten(),
                nn.Linear(448, 256),
                nn.ReLU(),
                nn.Linear(256, 4),
            )
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.gamma = config.gamma
        self.optimizer = torch.optim.RMSprop(
            self.online.parameters(),
            lr=config.learning_rate,
            alpha=config.rmsprop_alpha,
            eps=config.rmsprop_eps,
        )

    def update(self, batch: Any) -> float:
        """One update on a numpy ``Batch`` from ``ReplayMemory.sample``; returns the loss."""
        obs = torch.as_tensor(batch.obs).float() / 255.0
        next_obs = torch.as_tensor(batch.next_obs).float() / 255.0
        actions = torch.as_tensor(batch.actions, dtype=torch.int64)
        rewards = torch.as_tensor(batch.rewards, dtype=torch.float32)
        dones = torch.as_tensor(batch.dones, dtype=torch.float32)
        with torch.no_grad():
            y = rewards + self.gamma * (1.0 - dones) * self.target(next_obs).max(dim=1).values
        q = self.online(obs).gather(1, actions.unsqueeze(1)).squeeze(1)
        loss = F.mse_loss(q, y)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.item())


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _random_memory(capacity: int, transitions: int, seed: int = 0) -> Any:
    """A ReplayMemory holding ``transitions`` transitions of random frames in episodes of 200."""
    from dqnrobot.agent.replay import ReplayMemory

    rng = np.random.default_rng(seed)
    memory = ReplayMemory(capacity, seed=seed)
    # A pool of frames reused in a shifting order: drawing 100k fresh random frames would cost
    # more time than the memory itself, and the memory copies whatever it is given.
    pool = rng.integers(0, 256, (257, 30, 50), dtype=np.uint8)
    obs = np.stack([pool[0], pool[0]])
    for t in range(transitions):
        end = (t + 1) % 200 == 0
        nxt = np.stack([obs[1], pool[(t * 7 + 1) % 257]])
        memory.add(obs, int(rng.integers(4)), float(rng.normal()), nxt, end, False)
        obs = np.stack([pool[t % 257], pool[t % 257]]) if end else nxt
    return memory


def _interleaved(
    fns: dict[str, Callable[[], Any]], rounds: int, per_round: int
) -> dict[str, tuple[float, float]]:
    """Median (CPU ms, wall ms) per call of each fn, timed in alternating rounds."""
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    wall: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(per_round):
                fn()
            cpu[k].append((time.process_time() - c0) / per_round * 1e3)
            wall[k].append((time.perf_counter() - w0) / per_round * 1e3)
    return {k: (statistics.median(cpu[k]), statistics.median(wall[k])) for k in fns}


#: How many times the paper's run draws each transition while one target network lasts, with a
#: full memory: batch 32 x C 5,000 / capacity 100,000. The update benchmark keeps this ratio, so
#: the target-value cache (engine/cpu.py) saves there what it saves in a real run, and
#: its fills forward as many states per update (memory / C = 20) as they do there.
DRAWS_PER_TARGET = 32 * 5_000 / 100_000


#: The sides of the update benchmark, each in its own process (see ``_bench_updates``).
ROLES = ("baseline", "project", "baseline_kept_memory")


def _update_counts(quick: bool) -> tuple[int, int, int]:
    """(warm-up updates, timed rounds, updates per round) of the update benchmark; the warm-up
    fills oneDNN's primitive caches and the allocator's heap. A round is one target period."""
    return (4, 5, 4) if quick else (16, 12, 16)


def _update_plan(config: Config, quick: bool) -> tuple[int, int, int, Any, list[Any]]:
    """(warm-up updates, rounds, updates per round, memory, batches): the same in every worker.
    The memory is sized so that one round, one target period, draws each of its transitions
    ``DRAWS_PER_TARGET`` times on average."""
    warm, rounds, per_round = _update_counts(quick)
    timed = rounds * per_round
    size = round(per_round * config.batch_size / DRAWS_PER_TARGET)
    memory = _random_memory(size, size)
    batches = [memory.sample(config.batch_size) for _ in range(warm + timed)]
    return warm, rounds, per_round, memory, batches


def _update_worker(conn: Any, role: str, quick: bool) -> None:
    """One side of the update benchmark: times ``per_round`` updates whenever the parent asks.

    ``baseline`` is a plain script's process (glibc's default allocator); ``project`` and
    ``baseline_kept_memory`` set the allocator as ``dqnrobot run`` does
    (agent/engine/allocator.py), so the last one tells how much of the gap that alone makes."""
    from dqnrobot.agent.engine.allocator import keep_freed_memory
    from dqnrobot.agent.learner import DQNLearner

    torch.set_num_threads(THREADS)
    if role != "baseline":
        keep_freed_memory()
    config = load_config(str(experiments_dir() / "paper.toml"))
    warm, _, per_round, memory, batches = _update_plan(config, quick)
    it = iter(batches)
    if role == "project":
        learner = DQNLearner(config, seed=0)

        def step() -> None:
            cache = getattr(learner.engine, "cache", None)
            if learner.updates == warm and cache is not None:
                cache.hits = cache.misses = cache.forwarded = 0
            if learner.updates % per_round == 0:
                # Each round is one target's life: a clone empties the cache, and the round's
                # first update pays for the fill of the whole memory, as after a clone in a run.
                learner.sync_target()
            learner.update(next(it), memory)
    else:
        baseline = BaselineUpdate(config, seed=0)

        def step() -> None:
            baseline.update(next(it))

    for _ in range(warm):
        step()
    conn.send("ready")
    while (msg := conn.recv()) != "stop":
        if msg == "round":
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(per_round):
                step()
            conn.send(
                (
                    (time.process_time() - c0) / per_round * 1e3,
                    (time.perf_counter() - w0) / per_round * 1e3,
                )
            )
        elif msg == "extras":
            conn.send(_project_extras(learner, memory, batches[0].obs[0], config, quick, warm))


def _project_extras(
    learner: Any, memory: Any, obs: np.ndarray, config: Config, quick: bool, warm: int
) -> dict[str, Any]:
    """Act and sample times, and what the target-value cache did over the timed updates."""
    rng = np.random.default_rng(0)
    n = 20 if quick else 200
    act = _interleaved({"act": lambda: learner.act(obs, 0.0, rng)}, 5, n)
    sample = _interleaved({"sample": lambda: memory.sample(config.batch_size)}, 5, n)
    cache = getattr(learner.engine, "cache", None)
    return {
        "target_cache_hit_rate": cache.hits / max(1, cache.hits + cache.misses) if cache else None,
        "target_forwards_per_update": (
            cache.forwarded / max(1, learner.updates - warm) if cache else None
        ),
        "engine": learner.engine.describe(),
        "act_ms": act["act"][0],
        "sample_ms": sample["sample"][0],
    }


def _bench_updates(quick: bool) -> dict[str, Any]:
    """Baseline vs ``DQNLearner.update`` on the same fresh minibatches.

    Each side runs in its own process (``_update_worker``), and the rounds alternate between them,
    so a busy moment of this shared machine hits all alike. The baseline's process is a plain
    script's; the project's sets the allocator as training does. Each round of the project's
    updates is one target network's whole life (a sync right before it), drawn from a memory
    sized so that each transition is drawn ``DRAWS_PER_TARGET`` times a round, as in a paper run
    with a full memory: the round's first update pays for the cache's fill of the whole memory
    (memory / C = 20 target forwards an update, as there), and the median round includes it."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    conns, procs = {}, []
    for role in ROLES:
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_update_worker, args=(child, role, quick), daemon=True)
        proc.start()
        conns[role] = parent
        procs.append(proc)
    try:
        for conn in conns.values():
            conn.recv()  # "ready": built and warmed up
        _, rounds, _ = _update_counts(quick)
        cpu: dict[str, list[float]] = {r: [] for r in ROLES}
        wall: dict[str, list[float]] = {r: [] for r in ROLES}
        for _ in range(rounds):
            for role, conn in conns.items():
                conn.send("round")
                c, w = conn.recv()
                cpu[role].append(c)
                wall[role].append(w)
        conns["project"].send("extras")
        extras = conns["project"].recv()
        for conn in conns.values():
            conn.send("stop")
    finally:
        for proc in procs:
            proc.join(timeout=30)
            if proc.is_alive():
                proc.kill()
    med = {r: (statistics.median(cpu[r]), statistics.median(wall[r])) for r in ROLES}
    base, upd, kept = med["baseline"], med["project"], med["baseline_kept_memory"]
    return {
        "baseline_update_ms": base[0],
        "update_ms": upd[0],
        "update_speedup": base[0] / upd[0],
        "baseline_kept_memory_update_ms": kept[0],
        "update_speedup_same_allocator": kept[0] / upd[0],
        "baseline_update_wall_ms": base[1],
        "update_wall_ms": upd[1],
        **extras,
    }


def _bench_env(steps: int) -> dict[str, Any]:
    from dqnrobot.config import load_config
    from dqnrobot.experiment.envs import make_run_env

    env = make_run_env(load_config("method-d"), 1000)  # the paper's camera and rules
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.step(0)
    c0 = time.process_time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(4)))
        if terminated or truncated:
            env.reset(options={"start": "recover" if terminated else "train"})
    env.close()
    return {"env_steps_per_s": steps / (time.process_time() - c0)}


def _bench_train_loop(config: Config, quick: bool) -> dict[str, Any]:
    """End-to-end learning steps per second of the project's own loop (train_seed), after the
    warm-up: env step + replay add + sample + update + act, everything a run does per step.
    The target is cloned at the paper's draws-per-transition ratio for this run's memory."""
    from dqnrobot.experiment.loop import train_seed

    warmup = 300 if quick else 1_000
    learning = 300 if quick else 2_000
    # Clone the target as often, relative to this short run's memory (~warmup + learning / 2
    # transitions on average), as the paper does with a full one: the cache's fills forward as
    # many states per step (memory / C).
    clone_every = max(1, round(DRAWS_PER_TARGET * (warmup + learning / 2) / config.batch_size))
    cfg = load_config(
        "method-d",  # the heaviest method: Profit Sharing and best-target reuse on
        overrides=[
            f"warmup_steps={warmup}",
            f"test_interval={learning}",
            "num_tests=1",
            "test_max_steps=1",
            f"target_update_interval={clone_every}",
            f"precision={config.precision!r}",
            f"device={config.device!r}",
        ],
    )
    marks: list[tuple[int, float, float]] = []

    def progress(info: dict[str, Any]) -> None:
        if info["event"] == "step" and info["step"] > warmup:
            marks.append((info["step"], time.perf_counter(), time.process_time()))

    with tempfile.TemporaryDirectory() as tmp:
        train_seed(cfg, 0, Path(tmp) / "method-d" / "seed-0", progress, method="method-d")
    if len(marks) < 2:
        return {"train_steps_per_s": None, "train_loop": "dqnrobot.experiment.loop.train_seed"}
    (s0, w0, c0), (s1, w1, c1) = marks[0], marks[-1]
    return {
        "train_steps_per_s": (s1 - s0) / (c1 - c0),
        "train_steps_wall_per_s": (s1 - s0) / (w1 - w0),
        "train_loop": "dqnrobot.experiment.loop.train_seed (method-d)",
    }


#: Run in a fresh interpreter: a run's pieces with a full memory; prints JSON.
_RSS_SCRIPT = """
import json, resource, sys, torch
torch.set_num_threads(1)
from dqnrobot.agent.engine.allocator import keep_freed_memory
keep_freed_memory()  # as training does: the process keeps its peak heap
from dqnrobot.bench.train import _random_memory
from dqnrobot.config import load_config
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.experiment.envs import make_run_env
n, precision = int(sys.argv[1]), sys.argv[2]
config = load_config("method-d", overrides=[f"precision={precision!r}"])
env = make_run_env(config, config.train_max_steps)
test_env = make_run_env(config, config.test_max_steps)
env.reset(seed=0)
learner = DQNLearner(config, seed=0)
memory = _random_memory(n, n)
for _ in range(20):
    env.step(0)
    learner.update(memory.sample(config.batch_size))
state = learner.state_dict()  # a checkpoint is written every test: its copy counts too
ckpt = memory.state_dict()
print(json.dumps({
    "replay_transitions": len(memory),
    "replay_bytes_per_transition": memory.bytes_per_transition(),
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
}))
"""


def _bench_memory(config: Config) -> dict[str, Any]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", _RSS_SCRIPT, str(FULL_MEMORY), config.precision],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        return {"peak_rss_mb": None, "memory_error": proc.stderr.strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _cpu_flags() -> list[str]:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in have]
    return []


def _table(out: dict[str, Any]) -> str:
    rows = [
        ("baseline_update_ms", "plain fp32 eager update (yardstick)", "{:.2f}"),
        ("update_ms", f"DQNLearner.update ({out['precision']})", "{:.2f}"),
        ("update_speedup", "baseline / update  (target >= 5)", "{:.2f}"),
        ("baseline_kept_memory_update_ms", "  baseline, allocator set as training", "{:.2f}"),
        ("update_speedup_same_allocator", "  that / update", "{:.2f}"),
        ("target_cache_hit_rate", "  minibatch target values found cached", "{:.2f}"),
        ("target_forwards_per_update", "  target forwards / update (fills)", "{:.1f}"),
        ("act_ms", "DQNLearner.act, greedy", "{:.3f}"),
        ("sample_ms", "ReplayMemory.sample(32)", "{:.3f}"),
        ("env_steps_per_s", "make_env steps / s  (target >= 2000)", "{:.0f}"),
        ("train_steps_per_s", "learning steps / s  (target >= 200)", "{:.1f}"),
        ("train_steps_wall_per_s", "  the same per wall second", "{:.1f}"),
        ("replay_bytes_per_transition", "replay bytes / transition (<= 1600)", "{:.0f}"),
        ("peak_rss_mb", "peak RSS, full memory, MB (<= 800)", "{:.0f}"),
    ]
    lines = [f"{'key':30s} {'what':40s} {'value':>10s}"]
    for key, what, fmt in rows:
        v = out.get(key)
        lines.append(f"{key:30s} {what:40s} {fmt.format(v) if v is not None else 'missing':>10s}")
    lines.append(
        f"threads {out['threads']}, torch {out['torch']}, {out['cpu']} "
        f"({', '.join(out['cpu_flags'])}; torch capability {out['cpu_capability']}); "
        f"engine: {_engine_line(out.get('engine'))}"
    )
    return "\n".join(lines)


def _engine_line(engine: dict[str, Any] | None) -> str:
    if not engine:
        return "unknown"
    kernels = ", ".join(engine["kernels"]) or "none"
    return f"{engine['name']}, update {engine['update']}, kernels: {kernels}"


def bench_train(json_path: Path | None = None, quick: bool = False) -> dict[str, Any]:
    """Measure update / act / env / end-to-end training speed and a full run's memory.

    Args:
        json_path: also write the numbers to this JSON file.
        quick: fewer repetitions and shorter runs (a smoke test, under ~30 s); the numbers are
            noisier but have the same meaning.

    Returns:
        the numbers, also printed as a table. Times are medians of CPU milliseconds per call;
        ``*_wall_*`` keys are the wall-clock counterparts.
    """
    config = load_config(str(experiments_dir() / "paper.toml"))
    t0 = time.perf_counter()
    out: dict[str, Any] = {
        "precision": config.precision,
        "device": config.device,
        "threads": THREADS,
        "torch": torch.__version__,
        "cpu": _cpu_model(),
        "cpu_flags": _cpu_flags(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "quick": quick,
    }
    with _torch_threads(THREADS):
        out.update(_bench_updates(quick))
        out.update(_bench_env(1_000 if quick else 5_000))
        out.update(_bench_train_loop(config, quick))
    out.update(_bench_memory(config))
    out["bench_seconds"] = time.perf_counter() - t0
    print(_table(out))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n")
    return out
