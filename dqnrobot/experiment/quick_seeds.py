"""How many seeds per method ``make reproduce-quick`` trains when ``SEEDS`` is not given: as many
as fit its 30-minute budget on the engine this CPU runs (README's timings table).

    the bf16 engine (AMX-BF16)   5, the paper's: 20 runs in 21 min 57 s on a 2-core Xeon
    the fp32 engine (elsewhere)  1: 4 runs in 15 min 58 s on a 2-core AMD EPYC (AVX2), from a
                                 fresh clone (its install and the kernels' build included),
                                 where an update takes ~20 ms against ~4 ms on AMX; seeds 1-4
                                 took 56 min 18 s more there (16 runs of 6.3-6.9 min, two at a
                                 time)

``python -m dqnrobot.experiment.quick_seeds`` prints the number (the Makefile reads it) and, on
standard error, one line saying why.
"""

from __future__ import annotations

import sys

from dqnrobot.agent.engine.select import resolve_precision

#: Seeds per method where the bf16 engine runs natively (the paper's five).
ON_NATIVE_BF16 = 5
#: Seeds per method on every other CPU.
ELSEWHERE = 1


def quick_seeds() -> tuple[int, str]:
    """(seeds per method, why) for ``make reproduce-quick`` on this machine."""
    resolution = resolve_precision("auto", "cpu")
    if resolution.precision == "bf16":
        return ON_NATIVE_BF16, f"the bf16 engine runs here ({resolution.why}): the paper's 5 seeds"
    return ELSEWHERE, (
        f"the {resolution.precision} engine runs here ({resolution.why}): {ELSEWHERE} seed per "
        "method fits the quick run's 30 minutes; SEEDS=5 for the paper's five"
    )


if __name__ == "__main__":
    seeds, why = quick_seeds()
    print(f"reproduce-quick: {seeds} seed(s) per method: {why}", file=sys.stderr)
    print(seeds)
