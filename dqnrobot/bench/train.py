"""`dqnrobot bench train`: how fast the learner, the env and a whole training step are, and how much
memory a run with a full replay memory takes.

Every number is measured in this one process and run (except peak RSS, which gets a fresh
subprocess so that the other measurements do not inflate it). The yardstick is
:class:`BaselineUpdate`, a plain fp32 eager DQN update of the paper's network written here,
independently of ``dqnrobot.agent``; ``update_speedup`` is its time over the project's own
``DQNLearner.update`` on the same batches, timed in interleaved rounds so that the load of other
processes on this shared machine hits both alike. Times are CPU seconds of this process
(``time.process_time``): on a busy machine wall time also counts the moments another process had
the core, CPU time does not; the wall-clock medians are in the JSON too.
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
#: 2-core machine gets (experiment/runner.py, threads_per_job).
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


def _bench_updates(config: Config, quick: bool) -> dict[str, Any]:
    from dqnrobot.agent.learner import DQNLearner

    memory = _random_memory(5_000, 5_000)
    batches = [memory.sample(config.batch_size) for _ in range(32)]
    learner = DQNLearner(config, seed=0)
    baseline = BaselineUpdate(config, seed=0)
    it = {"b": 0, "l": 0}

    def base_step() -> None:
        baseline.update(batches[it["b"] % len(batches)])
        it["b"] += 1

    def learner_step() -> None:
        learner.update(batches[it["l"] % len(batches)])
        it["l"] += 1

    for _ in range(3 if quick else 10):  # warm-up: oneDNN primitive caches, allocator
        base_step()
        learner_step()
    times = _interleaved(
        {"baseline": base_step, "update": learner_step},
        rounds=5 if quick else 15,
        per_round=3 if quick else 10,
    )
    obs = batches[0].obs[0]
    rng = np.random.default_rng(0)
    act = _interleaved({"act": lambda: learner.act(obs, 0.0, rng)}, 5, 20 if quick else 200)
    sample = _interleaved(
        {"sample": lambda: memory.sample(config.batch_size)}, 5, 20 if quick else 200
    )
    base, upd = times["baseline"], times["update"]
    return {
        "baseline_update_ms": base[0],
        "update_ms": upd[0],
        "update_speedup": base[0] / upd[0],
        "baseline_update_wall_ms": base[1],
        "update_wall_ms": upd[1],
        "act_ms": act["act"][0],
        "sample_ms": sample["sample"][0],
    }


def _bench_env(steps: int) -> dict[str, Any]:
    try:
        from dqnrobot.env import make_env
    except ImportError as e:  # the env is another engineer's; say so instead of failing
        return {"env_steps_per_s": None, "env_missing": str(e)}
    env = make_env("figure8", "body", max_steps=1000)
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
    warm-up: env step + replay add + sample + update + act, everything a run does per step."""
    from dqnrobot.experiment.loop import train_seed

    warmup = 300 if quick else 1_000
    learning = 300 if quick else 2_000
    cfg = load_config(
        "method-d",  # the heaviest method: Profit Sharing and best-target reuse on
        overrides=[
            f"warmup_steps={warmup}",
            f"test_interval={learning}",
            "num_tests=1",
            "test_max_steps=1",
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
from dqnrobot.bench.train import _random_memory
from dqnrobot.config import load_config
from dqnrobot.agent.learner import DQNLearner
from dqnrobot.env import make_env
n, precision = int(sys.argv[1]), sys.argv[2]
config = load_config("method-d", overrides=[f"precision={precision!r}"])
env = make_env(config.track, config.camera, max_steps=config.train_max_steps)
test_env = make_env(config.track, config.camera, max_steps=config.test_max_steps)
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
        f"({', '.join(out['cpu_flags'])}; torch capability {out['cpu_capability']})"
    )
    return "\n".join(lines)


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
        out.update(_bench_updates(config, quick))
        out.update(_bench_env(1_000 if quick else 5_000))
        out.update(_bench_train_loop(config, quick))
    out.update(_bench_memory(config))
    out["bench_seconds"] = time.perf_counter() - t0
    print(_table(out))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n")
    return out
