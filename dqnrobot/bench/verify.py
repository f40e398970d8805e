"""`dqnrobot bench verify`: run every CPU-engine kernel beside the PyTorch operators it replaces
on a probe batch (agent/engine/checks.py) and print one line per kernel."""

from __future__ import annotations

import warnings

import torch


def bench_verify() -> bool:
    """Print ``<kernel> <outcome>`` per kernel and the engine a bf16 run would take here; True
    when every kernel this CPU can run matched the operators bit for bit."""
    from dqnrobot.agent.engine import checks, kernels

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # each outcome is printed below
        built = kernels.module() is not None
        results = checks.run_checks(warn=False)
    width = max(map(len, results))
    print(f"torch {torch.__version__}, extension {kernels.build_name() if built else 'not built'}")
    for name, outcome in results.items():
        mark = "ok" if outcome == "ok" else ("skipped" if _skipped(outcome) else "DIFFERS")
        detail = "" if outcome == "ok" else f"  ({outcome})"
        print(f"{name:{width}s}  {mark}{detail}")
    return built and all(r == "ok" or _skipped(r) for r in results.values())


def _skipped(outcome: str) -> bool:
    return outcome.startswith(("no AMX", "this torch has no"))
