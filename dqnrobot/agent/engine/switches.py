"""The engine's environment switches. Each only turns something off, to compare or to work
around a machine; none changes a number:

    DQNROBOT_KERNELS=0   build and use no C++ kernel: the PyTorch operators everywhere
                         (``kernels.ENABLED``)
    DQNROBOT_AMX=0       leave the AMX kernels out, and let ``precision = "auto"`` choose as on a
                         CPU without AMX-BF16 (``checks.AMX_ENABLED``, ``cpuinfo.cpu_features``)
    DQNROBOT_BY_HAND=0   the bf16 engine's update by autograd instead of by hand
                         (``cpu.BY_HAND``)
    DQNROBOT_CHECK_CACHE=0  run the kernels' self-checks in every process instead of reusing
                         the outcomes an earlier one saved (``check_cache``)

The names two of them had before (``RENAMED``) are still read until the next release, with one
warning line; the new name wins where both are set.
"""

from __future__ import annotations

import os
import warnings

#: Switch -> its name before this release (still read, with a warning).
RENAMED = {"DQNROBOT_KERNELS": "DQNROBOT_FUSED", "DQNROBOT_BY_HAND": "DQNROBOT_BACKPROP"}


def on(name: str) -> bool:
    """False where the switch ``name`` (or, unset, its old name) is ``"0"``.

    The old name of a renamed switch gives one ``FutureWarning`` (Python's category for a
    deprecation meant for the people running the program: a ``DeprecationWarning`` would be
    hidden from them by the default filters)."""
    old = RENAMED.get(name)
    value = os.environ.get(name)
    if old is not None and old in os.environ:
        warnings.warn(
            f"{old} is deprecated and will be removed in the next release: set {name} instead"
            + (f" ({name} is set and wins)" if value is not None else ""),
            FutureWarning,
            stacklevel=2,
        )
        if value is None:
            value = os.environ[old]
    return value != "0"
