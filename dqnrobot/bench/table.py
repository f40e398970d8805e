"""The results of `dqnrobot bench train`: this CPU's targets and the table the command prints.

The CPU facts (its model, the features that decide the engine) are the engine's own,
:mod:`dqnrobot.agent.engine.cpuinfo`; the targets depend on them (:func:`targets`).
"""

from __future__ import annotations

import platform
from typing import Any


def targets(features: dict[str, bool]) -> dict[str, tuple[str, float, str]]:
    """The bench's targets on a CPU with these features: key -> (">=" or "<=", bound, the CPUs
    it is set for). The default engine never loses to the plain one; on AMX-BF16 its update is
    at most 3.5 ms (and a run learns >= 200 steps/s); on an AVX2-only CPU (no AVX-512, no AMX) it
    is >= 2.5x the yardstick. The env and memory targets hold everywhere.

    Args:
        features: :func:`dqnrobot.agent.engine.cpuinfo.cpu_features`.
    """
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


def met(value: float | None, op: str, bound: float) -> bool | None:
    """Whether ``value`` meets the target ``op bound`` (None where it was not measured)."""
    if value is None:
        return None
    return value >= bound if op == ">=" else value <= bound


def _row_target(out: dict[str, Any], key: str) -> str:
    goal = out["targets"].get(key)
    if goal is None:
        return ""
    op, bound, where = goal
    ok = met(out.get(key), op, bound)
    verdict = "" if ok is None else (" ok" if ok else " MISSED")
    return f"{op} {bound:g} ({where}){verdict}"


def _engine_line(engine: dict[str, Any] | None) -> str:
    if not engine:
        return "unknown"
    kernels = ", ".join(engine["kernels"]) or "none"
    cache = "yes" if engine.get("target_cache") else "no"
    return f"{engine['name']}, update {engine['update']}, target cache {cache}, kernels: {kernels}"


def _rows(out: dict[str, Any]) -> list[tuple[str, str, str]]:
    engines = out["engines"]
    default = "default" if "default" in engines else "plain"
    resolved = out["resolved_precision"]
    rows: list[tuple[str, str, str]] = [
        ("ceiling_gflops", "fp32 GEMM ceiling, measured, GFLOP/s", "{:.1f}"),
        ("baseline_update_ms", "yardstick: plain fp32 eager update, ms", "{:.2f}"),
        ("plain_update_ms", "DQNLearner.update, plain engine (fp32), ms", "{:.2f}"),
        ("plain_speedup", "  yardstick / plain", "{:.2f}"),
        ("update_ms", f"DQNLearner.update, default ({resolved}), ms", "{:.2f}"),
        ("update_wall_ms", "  the same, wall ms", "{:.2f}"),
        ("update_speedup", "  yardstick / default", "{:.2f}"),
        ("default_vs_plain", "  plain / default", "{:.2f}"),
        ("update_gflop", "  nominal GFLOP per update (dense count)", "{:.3f}"),
        ("update_gflops", "  nominal GFLOP/s achieved", "{:.1f}"),
        ("update_ceiling_share", "  share of the measured ceiling", "{:.0%}"),
        ("target_cache_hit_rate", "  minibatch target values found cached", "{:.2f}"),
        ("target_forwards_per_update", "  target forwards / update (fills)", "{:.1f}"),
    ]
    for side in engines:
        if side not in ("baseline", "plain", "default"):
            key = side.replace("-", "_")
            rows += [
                (f"{key}_update_ms", f"DQNLearner.update, {side}, ms", "{:.2f}"),
                (f"{key}_speedup", "  yardstick / that", "{:.2f}"),
                (f"{key}_gflops", "  nominal GFLOP/s achieved", "{:.1f}"),
                (f"{key}_ceiling_share", "  share of the measured ceiling", "{:.0%}"),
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
    return rows


def render(out: dict[str, Any]) -> str:
    """The table `dqnrobot bench train` prints: the CPU, the engines, the measured ceiling, then
    one row per number with its target, and a note for every share of the ceiling above 100 %.

    Args:
        out: the bench's results (:func:`dqnrobot.bench.train.bench_train`).
    """
    resolved = out["resolved_precision"]
    features = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in out["cpu_features"].items())
    c = out.get("ceiling") or {}
    ceiling = (
        f"torch.mm of two {c.get('n')} x {c.get('n')} fp32 matrices, {c.get('threads')} thread, "
        f"best of {c.get('reps')}: {out['ceiling_gflops']:.1f} GFLOP/s (the better of "
        + ", ".join(f"{k} {v:.1f}" for k, v in out.get("ceiling_runs", {}).items())
        + ")"
        if out.get("ceiling_gflops")
        else "not measured"
    )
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
        f"ceiling   {ceiling}",
        "flops     nominal: counted from the network's shapes as a dense update "
        "(bench/ceiling.py, update_flops)",
        f"rounds    {out['update_rounds']} alternating rounds of {out['updates_per_round']} "
        f"updates per engine; loop: {out.get('train_learning_steps')} learning steps",
    ]
    lines = [*head, "", f"{'key':28s} {'what':44s} {'value':>9s}  target"]
    notes = out.get("above_ceiling", {})
    for key, what, fmt in _rows(out):
        v = out.get(key)
        value = fmt.format(v) if v is not None else "missing"
        mark = " *" if key in notes else ""
        lines.append(f"{key:28s} {what:44s} {value:>9s}{mark}  {_row_target(out, key)}".rstrip())
    for key, why in notes.items():
        lines.append(f"* {key} above 100 %: {why}")
    return "\n".join(lines)
