"""`dqnrobot bench train`: how fast the learner's engines, the env and a whole training step are on
this CPU, against what the core computes at most, and how much memory a run with a full replay
memory takes. About 5 minutes on any CPU kind (sized for an AVX2-only core, where a plain fp32
update takes ~90 ms), ``--quick`` under one.

Every number is measured in this one run, each job in a module of its own:

- the yardstick, :class:`~dqnrobot.bench.yardstick.YardstickUpdate`: a plain fp32 eager DQN
  update of the paper's network written independently of ``dqnrobot.agent``;
- the update benchmark (:mod:`dqnrobot.bench.update`): the yardstick and ``DQNLearner.update``
  with the plain engine, the default (``"auto"``: the engine agent/engine/select.py picks for
  this CPU) and the other fast CPU engine where it runs natively, each in its own process, in
  alternating rounds; ``update_speedup`` is the yardstick's time over the default's,
  ``default_vs_plain`` the plain engine's over the default's;
- the ceiling (:mod:`dqnrobot.bench.ceiling`): a large single-thread fp32 GEMM, measured right
  before and right after the update benchmark, the better of the two kept; each engine's
  ``*_gflops`` is the nominal FLOP count of a dense update over its time, and
  ``*_ceiling_share`` that over the ceiling, printed with its reason where it passes 100 %;
- the env and the end-to-end loop (at the default precision), in this process;
- the peak RSS (:mod:`dqnrobot.bench.memory`), in a fresh interpreter so that the other
  measurements do not inflate it;
- the targets and the table (:mod:`dqnrobot.bench.table`), from the CPU facts of the engine's
  own :mod:`~dqnrobot.agent.engine.cpuinfo`.

Times are CPU seconds of the measuring process (``time.process_time``): on a busy machine wall
time also counts the moments another process had the core, CPU time does not; wall-clock medians
are in the JSON.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqnrobot.bench import table
from dqnrobot.bench.ceiling import Ceiling, above_ceiling_reason, ceiling_share, gemm_ceiling
from dqnrobot.bench.memory import bench_memory
from dqnrobot.bench.update import DRAWS_PER_TARGET, bench_updates
from dqnrobot.bench.yardstick import THREADS, torch_threads
from dqnrobot.config import Config, experiments_dir, load_config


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


def loop_steps(quick: bool, update_ms: float | None) -> tuple[int, int]:
    """(warm-up steps, learning steps) of the end-to-end loop: as many learning steps as fit its
    time budget (45 CPU seconds, ``quick`` 8) at the measured update time plus ~1.5 ms for the
    rest of a step, within [300, 2,000] ([100, 300] with ``quick``): 2,000 on AMX, ~1,200 on an
    AVX2-only core (~35 ms a step there)."""
    warmup, budget_s, least, most = (300, 8.0, 100, 300) if quick else (1_000, 45.0, 300, 2_000)
    per_step_ms = (update_ms or 10.0) + 1.5
    return warmup, int(min(most, max(least, budget_s * 1e3 / per_step_ms)))


def _bench_train_loop(config: Config, quick: bool, update_ms: float | None) -> dict[str, Any]:
    """End-to-end learning steps per second of the project's own loop (train_seed) at the default
    precision, after the warm-up: env step + replay add + sample + update + act, everything a
    run does per step. The target is cloned at the paper's draws-per-transition ratio for this
    run's memory."""
    from dqnrobot.experiment.loop import train_seed

    warmup, learning = loop_steps(quick, update_ms)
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
    result: dict[str, Any] = {
        "train_loop": "dqnrobot.experiment.loop.train_seed (method-d)",
        "train_learning_steps": learning,
    }
    if len(marks) < 2:
        return {**result, "train_steps_per_s": None}
    (s0, w0, c0), (s1, w1, c1) = marks[0], marks[-1]
    return {
        **result,
        "train_steps_per_s": (s1 - s0) / (c1 - c0),
        "train_steps_wall_per_s": (s1 - s0) / (w1 - w0),
    }


def ceiling_keys(out: dict[str, Any], before: Ceiling, after: Ceiling) -> dict[str, Any]:
    """The ceiling (the better of the measurements before and after the updates) and each timed
    engine's share of it; a share above 1 gets its reason in ``above_ceiling``."""
    best = max((before, after), key=lambda c: c.gflops)
    keys: dict[str, Any] = {
        "ceiling": best.as_dict(),
        "ceiling_gflops": best.gflops,
        "ceiling_runs": {"before": before.gflops, "after": after.gflops},
        "flop_count": "nominal: a dense update's multiply-adds (bench/ceiling.py, update_flops)",
    }
    above: dict[str, str] = {}
    for side, e in out.get("engines", {}).items():
        e["ceiling_share"] = ceiling_share(e.get("gflops"), best.gflops)
        if side == ("default" if "default" in out["engines"] else "plain"):
            key = "update_ceiling_share"
        elif side in ("baseline", "plain", "default"):
            continue
        else:
            key = f"{side.replace('-', '_')}_ceiling_share"
        keys[key] = e["ceiling_share"]
        if e["ceiling_share"] is not None and e["ceiling_share"] > 1:
            above[key] = above_ceiling_reason(e.get("engine"))
    keys["above_ceiling"] = above
    return keys


def bench_train(json_path: Path | None = None, quick: bool = False) -> dict[str, Any]:
    """Measure the engines' update speed against this core's measured fp32 GEMM ceiling, act /
    env / end-to-end training speed and a full run's memory; about 5 minutes on any CPU kind,
    ``quick`` under 1.

    Args:
        json_path: also write the numbers to this JSON file.
        quick: fewer repetitions and shorter runs (a smoke test); the numbers are noisier but
            have the same meaning.

    Returns:
        the numbers, also printed as a table. Times are medians of CPU milliseconds per call;
        ``*_wall_*`` keys are the wall-clock counterparts; ``targets`` holds this CPU's targets
        (:func:`.table.targets`) and ``targets_met`` whether each was reached.
    """
    from dqnrobot.agent.engine import cpuinfo

    config = dataclasses.replace(load_config(str(experiments_dir() / "paper.toml")), device="cpu")
    t0 = time.perf_counter()
    features = cpuinfo.cpu_features()
    out: dict[str, Any] = {
        "precision": config.precision,
        "device": config.device,
        "threads": THREADS,
        "torch": torch.__version__,
        "cpu": cpuinfo.cpu_model(),
        "cpu_features": features,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "quick": quick,
    }
    seconds: dict[str, float] = {}
    with torch_threads(THREADS):
        t = time.perf_counter()
        before = gemm_ceiling()
        out.update(bench_updates(config, quick))
        after = gemm_ceiling()
        out.update(ceiling_keys(out, before, after))
        seconds["updates"] = time.perf_counter() - t
        t = time.perf_counter()
        out.update(_bench_env(1_000 if quick else 5_000))
        seconds["env"] = time.perf_counter() - t
        t = time.perf_counter()
        out.update(_bench_train_loop(config, quick, out.get("update_ms")))
        seconds["loop"] = time.perf_counter() - t
    t = time.perf_counter()
    out.update(bench_memory(config))
    seconds["memory"] = time.perf_counter() - t
    out["targets"] = table.targets(features)
    out["targets_met"] = {
        k: table.met(out.get(k), op, b) for k, (op, b, _) in out["targets"].items()
    }
    out["seconds"] = seconds
    out["bench_seconds"] = time.perf_counter() - t0
    print(table.render(out))
    parts = ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())
    print(f"bench: {out['bench_seconds']:.0f} s wall ({parts})")
    if json_path is not None:
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n")
    return out
