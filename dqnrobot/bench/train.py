"""`dqnrobot bench train`: how fast the learner's engines, the env and a whole training step are on
this CPU, and how much memory a run with a full replay memory takes. About 5 minutes on any CPU
kind (sized for an AVX2-only core, where a plain fp32 update takes ~90 ms), ``--quick`` under one.

Every number is measured in this one run. The yardstick is :class:`YardstickUpdate`, a plain fp32
eager DQN update of the paper's network written here, independently of ``dqnrobot.agent``. Against
it the bench times, on the same minibatches, ``DQNLearner.update`` with the plain engine
(``precision = "fp32"``, the reference), with the default (``experiments/paper.toml``'s precision,
``"auto"``: the engine agent/engine/select.py picks for this CPU) and with the other fast CPU
engine where it differs and runs natively here (bf16 is never timed on a CPU without AMX-BF16: it
would be emulated there, several times slower than fp32). Each side runs in its own process (the
yardstick's a plain script's, the learner's with the allocator set as training sets it), timed in
alternating rounds so that the load of other processes on this shared machine hits all alike.
``update_speedup`` is the yardstick's time over the default's, ``default_vs_plain`` the plain
engine's over the default's. The targets depend on the CPU (:func:`targets`).

``update_gflops`` is the default's update in GFLOP/s, counted from the network's shapes
(:func:`update_flops`), and ``update_peak_share`` its share of the core's fp32 peak
(:func:`fp32_peak`, an assumption printed with the table; bf16 on AMX tiles can exceed it).

The env and the end-to-end loop (at the default precision) are measured in this process; peak RSS
gets a fresh subprocess so that the other measurements do not inflate it. Times are CPU seconds
of the measuring process (``time.process_time``): on a busy machine wall time also counts the
moments another process had the core, CPU time does not; wall-clock medians are in the JSON.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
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


class YardstickUpdate:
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


# -- what an update computes, and what the core could ------------------------------------------

#: The paper's network, as the yardstick builds it: a state of 2 frames of 30 x 50, conv 32@8x8
#: (valid) -> 2x2 max-pool -> conv 32@8x8 -> 2x2 max-pool -> fc 448 -> 256 -> fc 256 -> 4.
STATE_SHAPE = (2, 30, 50)
CHANNELS, KERNEL, POOL, HIDDEN, ACTIONS = 32, 8, 2, 256, 4


def layer_macs(state_shape: tuple[int, int, int] = STATE_SHAPE) -> dict[str, int]:
    """Multiply-adds of each weighted layer's forward for one state, from the network's shapes
    (conv1 23 x 43 outputs of 2 x 8 x 8 inputs each, conv2 4 x 14 of 32 x 8 x 8, fc1, fc2)."""
    c, h, w = state_shape
    macs = {}
    h, w = h - KERNEL + 1, w - KERNEL + 1
    macs["conv1"] = CHANNELS * h * w * c * KERNEL * KERNEL
    h, w = h // POOL - KERNEL + 1, w // POOL - KERNEL + 1
    macs["conv2"] = CHANNELS * h * w * CHANNELS * KERNEL * KERNEL
    flat = CHANNELS * (h // POOL) * (w // POOL)
    macs["fc1"] = flat * HIDDEN
    macs["fc2"] = HIDDEN * ACTIONS
    return macs


def update_flops(batch_size: int, target_forwards: float) -> float:
    """FLOPs of one DQN update of the paper's network, 2 per multiply-add of its conv and linear
    layers (F = the sum of :func:`layer_macs`, ~7.84 M multiply-adds per state):

    - the online network's forward of the ``batch_size`` states: F each;
    - its backward: every layer's weight gradient (F) and every layer's input gradient but
      conv1's (its input is the observation, which needs none): 2F - conv1 each;
    - the target network's forwards: ``target_forwards`` states. Without a target-value cache
      that is the minibatch's next states (``batch_size``); with one, what its fills and misses
      forwarded per update (the bench's ``target_forwards_per_update``, ~20 in the paper's run).

    Biases, ReLUs, pooling, the loss and RMSProp (a few FLOPs for each of ~0.19 M parameters) are
    left out, under 1 % of the total; so is Double DQN's online forward of the next states (the
    paper's config has none). At a batch of 32: 1.75 GFLOP with 32 target states, 1.56 with 20.
    """
    macs = layer_macs()
    forward = sum(macs.values())
    online = batch_size * (forward + 2 * forward - macs["conv1"])
    return 2.0 * (online + target_forwards * forward)


#: fp32 lanes of one vector FMA, widest ISA first; the peak takes the widest the CPU has (as
#: cpuinfo.cpu_features gives it: an ISA cap lowers it as it lowers what the kernels may use).
FMA_LANES = (("AVX-512", 16), ("AVX2", 8), ("NEON", 4))
#: FMA units per core the peak assumes: two (Intel cores since Haswell, AMD Zen, Arm Neoverse
#: and Apple cores have two or more; some AVX-512 parts fuse theirs into one 512-bit unit).
FMA_UNITS = 2


def _lscpu_max_mhz() -> float | None:
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        proc = subprocess.run(
            ["lscpu"],
            capture_output=True,
            text=True,
            env={**os.environ, "LC_ALL": "C"},
            timeout=10,
            check=False,
        )
        for line in proc.stdout.splitlines():
            if line.startswith("CPU max MHz:"):
                with contextlib.suppress(ValueError):
                    return float(line.split(":", 1)[1])
    return None


def cpu_mhz() -> tuple[float | None, str]:
    """The core clock the peak assumes (MHz) and where it was read: lscpu's "CPU max MHz" (the
    clock one busy core reaches), else /proc/cpuinfo's "cpu MHz", else cpufreq's maximum."""
    mhz = _lscpu_max_mhz()
    if mhz:
        return mhz, 'lscpu "CPU max MHz"'
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                return float(line.split(":", 1)[1]), '/proc/cpuinfo "cpu MHz"'
    with contextlib.suppress(OSError, ValueError):
        khz = Path("/sys/devices/system/cpu/cpu0/cpufreq/cpuinfo_max_freq").read_text()
        return float(khz) / 1e3, "cpufreq cpuinfo_max_freq"
    return None, "no clock found"


def fp32_peak(features: dict[str, bool], mhz: float | None) -> tuple[float | None, str]:
    """One core's fp32 peak in GFLOP/s: FMA lanes x 2 (a multiply and an add) x
    :data:`FMA_UNITS` x GHz, and a line stating the assumption; None where the vector ISA or the
    clock is unknown."""
    lanes = next(
        (
            (isa, n)
            for isa, n in FMA_LANES
            if features.get(isa) and (isa != "AVX2" or features.get("FMA"))
        ),
        None,
    )
    if lanes is None or not mhz:
        return None, "fp32 peak unknown (" + ("no clock" if lanes else "no FMA vector ISA") + ")"
    isa, n = lanes
    peak = n * 2 * FMA_UNITS * mhz / 1e3
    return peak, (
        f"{n} fp32 lanes ({isa}) x 2 FLOP/FMA x {FMA_UNITS} FMA units (assumed) x "
        f"{mhz / 1e3:.2f} GHz = {peak:.1f} GFLOP/s"
    )


# -- per-CPU targets ---------------------------------------------------------------------------


def targets(features: dict[str, bool]) -> dict[str, tuple[str, float, str]]:
    """The bench's targets on a CPU with these features: key -> (">=" or "<=", bound, the CPUs
    it is set for). The default engine never loses to the plain one; on AMX-BF16 its update is
    at most 3.5 ms (and a run learns >= 200 steps/s); on an AVX2-only CPU (no AVX-512, no AMX) it
    is >= 2.5x the yardstick. The env and memory targets hold everywhere."""
    out: dict[str, tuple[str, float, str]] = {"default_vs_plain": (">=", 1.0, "every CPU")}
    if features.get("AMX-BF16"):
        out["update_ms"] = ("<=", 3.5, "AMX-BF16")
        out["train_steps_per_s"] = (">=", 200.0, "AMX-BF16")
    elif features.get("AVX2") and not features.get("AVX-512"):
        out["update_speedup"] = (">=", 2.5, "AVX2-only")
    out["env_steps_per_s"] = (">=", 2000.0, "every CPU")
    out["replay_bytes_per_transition"] = ("<=", 1600.0, "every CPU")
    out["peak_rss_mb"] = ("<=", 800.0, "every CPU")
    return out


def _met(value: float | None, op: str, bound: float) -> bool | None:
    if value is None:
        return None
    return value >= bound if op == ">=" else value <= bound


# -- the update benchmark ----------------------------------------------------------------------

#: How many times the paper's run draws each transition while one target network lasts, with a
#: full memory: batch 32 x C 5,000 / capacity 100,000. The update benchmark keeps this ratio, so
#: the target-value cache (engine/cpu.py) saves there what it saves in a real run, and
#: its fills forward as many states per update (memory / C = 20) as they do there.
DRAWS_PER_TARGET = 32 * 5_000 / 100_000


def update_sides(config: Config) -> tuple[dict[str, str | None], dict[str, str], Any]:
    """What the update benchmark times here: side -> precision (None: the yardstick), the engines
    it leaves out -> why, and the default's :class:`~dqnrobot.agent.engine.select.Resolution`.

    The sides: ``baseline`` (the yardstick), ``plain`` (``precision = "fp32"``), ``default``
    (``config.precision``, as a run builds it) unless it resolves to the plain engine, and the
    fast CPU engine the default is not ("bf16" or "fp32-fast"); bf16 only where its update by
    hand runs natively (AMX-BF16): elsewhere it is slow."""
    from dqnrobot.agent.engine import cpuinfo, select

    res = select.resolve_precision(config.precision, "cpu")
    sides: dict[str, str | None] = {"baseline": None, "plain": "fp32"}
    skipped: dict[str, str] = {}
    if res.precision == "fp32":
        skipped["default"] = "the default is the plain engine here: timed once, as plain"
    else:
        sides["default"] = config.precision
    for precision in ("bf16", "fp32-fast"):
        if precision == res.precision:
            continue
        if precision == "bf16":
            native, why = select.native_bf16_update()
            if not native:
                features = cpuinfo.cpu_features()
                emulated = not any(features[n] for n in ("AMX-BF16", "AVX512-BF16", "ARM-BF16"))
                skipped["bf16"] = why + (
                    ": bf16 would be emulated, several times slower than fp32" if emulated else ""
                )
                continue
        sides[precision] = precision
    return sides, skipped, res


def _update_counts(quick: bool) -> tuple[int, int, int]:
    """(warm-up updates, most timed rounds, updates per round) of the update benchmark; the
    warm-up fills oneDNN's primitive caches and the allocator's heap. A round is one target
    period. Sized for an AVX2-only core (~90 ms a plain fp32 update, 3 sides): ~45 s of rounds,
    ~5 s with ``quick``; :func:`_round_budget` stops earlier on a slower one."""
    return (3, 5, 4) if quick else (12, 12, 16)


def _round_budget(quick: bool) -> tuple[int, float]:
    """(fewest rounds, seconds after which no new round starts) of the update benchmark."""
    return (3, 15.0) if quick else (5, 120.0)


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


def learner_step(learner: Any, memory: Any, warm: int, per_round: int) -> Callable[[Any], None]:
    """One ``learner.update`` in the bench's protocol: each round of ``per_round`` updates is one
    target network's whole life (a sync right before it empties the target-value cache, and the
    round's first update pays for the fill of the whole memory, as after a clone in a run); the
    cache's counters restart after the ``warm`` warm-up updates."""

    def step(batch: Any) -> None:
        cache = getattr(learner.engine, "cache", None)
        if learner.updates == warm and cache is not None:
            cache.hits = cache.misses = cache.forwarded = 0
        if learner.updates % per_round == 0:
            learner.sync_target()
        learner.update(batch, memory)

    return step


def _update_worker(conn: Any, precision: str | None, quick: bool) -> None:
    """One side of the update benchmark: times ``per_round`` updates whenever the parent asks.

    ``precision`` None is the yardstick, in a plain script's process (glibc's default
    allocator); the learner's sides set the allocator as ``dqnrobot run`` does
    (agent/engine/allocator.py)."""
    try:
        from dqnrobot.agent.engine.allocator import keep_freed_memory
        from dqnrobot.agent.learner import DQNLearner

        torch.set_num_threads(THREADS)
        if precision is not None:
            keep_freed_memory()
        config = load_config(str(experiments_dir() / "paper.toml"))
        warm, _, per_round, memory, batches = _update_plan(config, quick)
        it = iter(batches)
        learner = None
        update: Callable[[Any], object]  # the engine's step, or the yardstick's (returns a loss)
        if precision is not None:
            cfg = dataclasses.replace(config, precision=precision, device="cpu")
            learner = DQNLearner(cfg, seed=0)
            update = learner_step(learner, memory, warm, per_round)
        else:
            update = YardstickUpdate(config, seed=0).update
        for _ in range(warm):
            update(next(it))
    except Exception as exc:  # reported, and this side left out: the others still run
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    while (msg := conn.recv()) != "stop":
        if msg == "round":
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(per_round):
                update(next(it))
            conn.send(
                (
                    (time.process_time() - c0) / per_round * 1e3,
                    (time.perf_counter() - w0) / per_round * 1e3,
                )
            )
        elif msg == "stats":
            conn.send(_learner_stats(learner, warm, config) if learner is not None else {})
        elif msg == "act":
            conn.send(_act_and_sample(learner, memory, batches[0].obs[0], config, quick))


def _learner_stats(learner: Any, warm: int, config: Config) -> dict[str, Any]:
    """The engine that ran and what its target-value cache did over the timed updates."""
    cache = getattr(learner.engine, "cache", None)
    timed = max(1, learner.updates - warm)
    return {
        "resolved": learner.config.precision,
        "engine": learner.engine.describe(),
        "target_cache_hit_rate": cache.hits / max(1, cache.hits + cache.misses) if cache else None,
        # states the target network forwarded per update: the cache's fills and misses, or
        # without a cache the minibatch's next states
        "target_forwards_per_update": (
            cache.forwarded / timed if cache is not None else float(config.batch_size)
        ),
    }


def _act_and_sample(
    learner: Any, memory: Any, obs: np.ndarray, config: Config, quick: bool
) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    n = 20 if quick else 200
    act = _interleaved({"act": lambda: learner.act(obs, 0.0, rng)}, 5, n)
    sample = _interleaved({"sample": lambda: memory.sample(config.batch_size)}, 5, n)
    return {"act_ms": act["act"][0], "sample_ms": sample["sample"][0]}


def _bench_updates(config: Config, quick: bool) -> dict[str, Any]:
    """The yardstick and the learner's engines (:func:`update_sides`) on the same fresh
    minibatches.

    Each side runs in its own process (``_update_worker``), and the rounds alternate between them,
    so a busy moment of this shared machine hits all alike. Each round of a learner's updates is
    one target network's whole life (a sync right before it), drawn from a memory sized so that
    each transition is drawn ``DRAWS_PER_TARGET`` times a round, as in a paper run with a full
    memory: the round's first update pays for the cache's fill of the whole memory (memory / C =
    20 target forwards an update, as there), and the median round includes it."""
    import multiprocessing as mp

    sides, skipped, res = update_sides(config)
    ctx = mp.get_context("spawn")
    conns, procs, errors = {}, [], {}
    for side, precision in sides.items():
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_update_worker, args=(child, precision, quick), daemon=True)
        proc.start()
        conns[side] = parent
        procs.append(proc)
    stats: dict[str, dict[str, Any]] = {}
    extras: dict[str, Any] = {}
    _, rounds, per_round = _update_counts(quick)
    fewest, budget = _round_budget(quick)
    cpu: dict[str, list[float]] = {}
    wall: dict[str, list[float]] = {}
    try:
        for side in list(conns):
            kind, message = conns[side].recv()  # built and warmed up, or failed
            if kind == "error":
                errors[side] = message
                del conns[side]
        cpu = {s: [] for s in conns}
        wall = {s: [] for s in conns}
        t0 = time.perf_counter()
        for i in range(rounds):
            if i >= fewest and time.perf_counter() - t0 > budget:
                break
            for side, conn in conns.items():
                conn.send("round")
                c, w = conn.recv()
                cpu[side].append(c)
                wall[side].append(w)
        for side, conn in conns.items():
            conn.send("stats")
            stats[side] = conn.recv()
        first = "default" if "default" in conns else "plain"
        if first in conns:
            conns[first].send("act")
            extras = conns[first].recv()
        for conn in conns.values():
            conn.send("stop")
    finally:
        for proc in procs:
            proc.join(timeout=30)
            if proc.is_alive():
                proc.kill()
    return _update_results(config, sides, skipped, res, cpu, wall, stats, errors, extras, per_round)


def _update_results(
    config: Config,
    sides: dict[str, str | None],
    skipped: dict[str, str],
    res: Any,
    cpu: dict[str, list[float]],
    wall: dict[str, list[float]],
    stats: dict[str, dict[str, Any]],
    errors: dict[str, str],
    extras: dict[str, Any],
    per_round: int,
) -> dict[str, Any]:
    """The update benchmark's keys: one entry per timed engine in ``engines``, and flat keys for
    the default (``update_ms``, ``update_speedup``, ``default_vs_plain``, ``update_gflops``...)."""
    ms = {s: statistics.median(v) for s, v in cpu.items() if v}
    base = ms.get("baseline")
    default_side = "default" if "default" in sides else "plain"
    engines: dict[str, dict[str, Any]] = {}
    for side, precision in sides.items():
        if side not in ms:
            continue
        st = stats.get(side, {})
        forwards = st.get("target_forwards_per_update", float(config.batch_size))
        flops = update_flops(config.batch_size, forwards)
        engines[side] = {
            "precision": precision,
            **st,
            "target_forwards_per_update": forwards,
            "update_ms": ms[side],
            "update_wall_ms": statistics.median(wall[side]),
            "speedup": base / ms[side] if base else None,
            "gflop_per_update": flops / 1e9,
            "gflops": flops / (ms[side] * 1e6),
        }
    out: dict[str, Any] = {
        "resolved_precision": res.precision,
        "resolution_why": res.why,
        "engines": engines,
        "not_timed": skipped,
        "update_errors": errors,
        "update_rounds": len(next(iter(cpu.values()), [])),
        "updates_per_round": per_round,
    }
    out["baseline_update_ms"] = base
    out["baseline_update_wall_ms"] = engines.get("baseline", {}).get("update_wall_ms")
    plain = engines.get("plain", {})
    out["plain_update_ms"] = plain.get("update_ms")
    out["plain_speedup"] = plain.get("speedup")
    for side in sides:
        if side not in ("baseline", "plain", "default") and side in engines:
            key = side.replace("-", "_")
            out[f"{key}_update_ms"] = engines[side]["update_ms"]
            out[f"{key}_speedup"] = engines[side]["speedup"]
            out[f"{key}_gflops"] = engines[side]["gflops"]
    d = engines.get(default_side, {})
    out["update_ms"] = d.get("update_ms")
    out["update_wall_ms"] = d.get("update_wall_ms")
    out["update_speedup"] = d.get("speedup")
    out["default_vs_plain"] = (
        plain["update_ms"] / d["update_ms"] if plain and d.get("update_ms") else None
    )
    out["engine"] = d.get("engine")
    out["target_cache_hit_rate"] = d.get("target_cache_hit_rate")
    out["target_forwards_per_update"] = d.get("target_forwards_per_update")
    out["update_gflop"] = d.get("gflop_per_update")
    out["update_gflops"] = d.get("gflops")
    out.update(extras)
    return out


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


def _loop_steps(quick: bool, update_ms: float | None) -> tuple[int, int]:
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

    warmup, learning = _loop_steps(quick, update_ms)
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


def _row_target(out: dict[str, Any], key: str) -> str:
    goal = out["targets"].get(key)
    if goal is None:
        return ""
    op, bound, where = goal
    met = _met(out.get(key), op, bound)
    verdict = "" if met is None else (" ok" if met else " MISSED")
    return f"{op} {bound:g} ({where}){verdict}"


def _table(out: dict[str, Any]) -> str:
    engines = out["engines"]
    default = "default" if "default" in engines else "plain"
    resolved = out["resolved_precision"]
    rows: list[tuple[str, str, str]] = [
        ("baseline_update_ms", "yardstick: plain fp32 eager update, ms", "{:.2f}"),
        ("plain_update_ms", "DQNLearner.update, plain engine (fp32), ms", "{:.2f}"),
        ("plain_speedup", "  yardstick / plain", "{:.2f}"),
        ("update_ms", f"DQNLearner.update, default ({resolved}), ms", "{:.2f}"),
        ("update_wall_ms", "  the same, wall ms", "{:.2f}"),
        ("update_speedup", "  yardstick / default", "{:.2f}"),
        ("default_vs_plain", "  plain / default", "{:.2f}"),
        ("update_gflop", "  GFLOP per update (update_flops)", "{:.3f}"),
        ("update_gflops", "  achieved GFLOP/s", "{:.1f}"),
        ("update_peak_share", "  share of the core's fp32 peak", "{:.0%}"),
        ("target_cache_hit_rate", "  minibatch target values found cached", "{:.2f}"),
        ("target_forwards_per_update", "  target forwards / update (fills)", "{:.1f}"),
    ]
    for side in engines:
        if side not in ("baseline", "plain", "default"):
            key = side.replace("-", "_")
            rows += [
                (f"{key}_update_ms", f"DQNLearner.update, {side}, ms", "{:.2f}"),
                (f"{key}_speedup", "  yardstick / that", "{:.2f}"),
                (f"{key}_gflops", "  achieved GFLOP/s", "{:.1f}"),
            ]
    rows += [
        ("act_ms", f"DQNLearner.act, greedy ({default}), ms", "{:.3f}"),
        ("sample_ms", "ReplayMemory.sample(32), ms", "{:.3f}"),
        ("env_steps_per_s", "make_env steps / s", "{:.0f}"),
        ("train_steps_per_s", f"learning steps / s ({resolved})", "{:.1f}"),
        ("train_steps_wall_per_s", "  the same per wall second", "{:.1f}"),
        ("replay_bytes_per_transition", "replay bytes / transition", "{:.0f}"),
        ("peak_rss_mb", "peak RSS, full memory, MB", "{:.0f}"),
    ]
    features = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in out["cpu_features"].items())
    head = [
        f"cpu       {out['cpu']} ({platform.machine()}); torch {out['torch']}, "
        f"capability {out['cpu_capability']}; {out['threads']} thread",
        f"features  {features}",
        f"default   precision {out['precision']!r} -> {resolved!r}: {out['resolution_why']}",
        f"          engine: {_engine_line(out.get('engine'))}",
    ]
    head += [f"not timed {side}: {why}" for side, why in out["not_timed"].items()]
    head += [f"FAILED    {side}: {why}" for side, why in out["update_errors"].items()]
    head += [
        f"peak      {out['peak_note']} ({out['mhz_source']})",
        f"rounds    {out['update_rounds']} alternating rounds of {out['updates_per_round']} "
        f"updates per engine; loop: {out.get('train_learning_steps')} learning steps",
    ]
    lines = [*head, "", f"{'key':28s} {'what':44s} {'value':>9s}  target"]
    for key, what, fmt in rows:
        v = out.get(key)
        value = fmt.format(v) if v is not None else "missing"
        lines.append(f"{key:28s} {what:44s} {value:>9s}  {_row_target(out, key)}".rstrip())
    return "\n".join(lines)


def _engine_line(engine: dict[str, Any] | None) -> str:
    if not engine:
        return "unknown"
    kernels = ", ".join(engine["kernels"]) or "none"
    cache = "yes" if engine.get("target_cache") else "no"
    return f"{engine['name']}, update {engine['update']}, target cache {cache}, kernels: {kernels}"


def bench_train(json_path: Path | None = None, quick: bool = False) -> dict[str, Any]:
    """Measure the engines' update speed, act / env / end-to-end training speed and a full
    run's memory; about 5 minutes on any CPU kind, ``quick`` under 1.

    Args:
        json_path: also write the numbers to this JSON file.
        quick: fewer repetitions and shorter runs (a smoke test); the numbers are noisier but
            have the same meaning.

    Returns:
        the numbers, also printed as a table. Times are medians of CPU milliseconds per call;
        ``*_wall_*`` keys are the wall-clock counterparts; ``targets`` holds this CPU's targets
        (:func:`targets`) and ``targets_met`` whether each was reached.
    """
    from dqnrobot.agent.engine import cpuinfo

    config = dataclasses.replace(load_config(str(experiments_dir() / "paper.toml")), device="cpu")
    t0 = time.perf_counter()
    features = cpuinfo.cpu_features()
    mhz, mhz_source = cpu_mhz()
    peak, peak_note = fp32_peak(features, mhz)
    out: dict[str, Any] = {
        "precision": config.precision,
        "device": config.device,
        "threads": THREADS,
        "torch": torch.__version__,
        "cpu": cpuinfo.cpu_model(),
        "cpu_features": features,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_mhz": mhz,
        "mhz_source": mhz_source,
        "peak_gflops": peak,
        "peak_note": peak_note,
        "quick": quick,
    }
    seconds: dict[str, float] = {}
    with _torch_threads(THREADS):
        t = time.perf_counter()
        out.update(_bench_updates(config, quick))
        seconds["updates"] = time.perf_counter() - t
        gflops = out.get("update_gflops")
        out["update_peak_share"] = gflops / peak if gflops and peak else None
        t = time.perf_counter()
        out.update(_bench_env(1_000 if quick else 5_000))
        seconds["env"] = time.perf_counter() - t
        t = time.perf_counter()
        out.update(_bench_train_loop(config, quick, out.get("update_ms")))
        seconds["loop"] = time.perf_counter() - t
    t = time.perf_counter()
    out.update(_bench_memory(config))
    seconds["memory"] = time.perf_counter() - t
    out["targets"] = targets(features)
    out["targets_met"] = {k: _met(out.get(k), op, b) for k, (op, b, _) in out["targets"].items()}
    out["seconds"] = seconds
    out["bench_seconds"] = time.perf_counter() - t0
    print(_table(out))
    parts = ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())
    print(f"bench: {out['bench_seconds']:.0f} s wall ({parts})")
    if json_path is not None:
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n")
    return out
