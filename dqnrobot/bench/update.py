"""The update benchmark of `dqnrobot bench train`: the yardstick and the learner's engines, each
in its own process, timed in alternating rounds on the same fresh minibatches.

The sides (:func:`update_sides`): the yardstick
(:class:`~dqnrobot.bench.yardstick.YardstickUpdate`), ``DQNLearner.update`` with the plain
engine (``precision = "fp32"``), with the default (``experiments/paper.toml``'s precision,
``"auto"``) and with the other fast CPU engine where it differs and runs natively here. Each
round of a learner's updates is one target network's whole life, drawn from a memory sized so
that each transition is drawn as often per target as in a paper run (:data:`DRAWS_PER_TARGET`).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from dqnrobot.bench.ceiling import update_flops
from dqnrobot.bench.yardstick import THREADS, YardstickUpdate, interleaved, random_memory
from dqnrobot.config import Config, experiments_dir, load_config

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


def update_counts(quick: bool) -> tuple[int, int, int]:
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
    warm, rounds, per_round = update_counts(quick)
    timed = rounds * per_round
    size = round(per_round * config.batch_size / DRAWS_PER_TARGET)
    memory = random_memory(size, size)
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
    act = interleaved({"act": lambda: learner.act(obs, 0.0, rng)}, 5, n)
    sample = interleaved({"sample": lambda: memory.sample(config.batch_size)}, 5, n)
    return {"act_ms": act["act"][0], "sample_ms": sample["sample"][0]}


def bench_updates(config: Config, quick: bool) -> dict[str, Any]:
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
    _, rounds, per_round = update_counts(quick)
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
