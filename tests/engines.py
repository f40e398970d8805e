"""The CPU engines the tests run, in one place: the fp32 one on every CPU, the bf16 one where it
runs natively (AMX-BF16 and its kernels; elsewhere bf16 is emulated, many times slower, and not
what "auto" picks, so its tests skip with the reason)."""

from __future__ import annotations

import pytest

from dqnrobot.agent.engine.select import native_bf16_update

NATIVE_BF16, WHY_NOT_BF16 = native_bf16_update()

#: ``precision`` values of the fast CPU engines, as pytest params.
FAST_PRECISIONS = [
    pytest.param("bf16", marks=pytest.mark.skipif(not NATIVE_BF16, reason=WHY_NOT_BF16)),
    "fp32-fast",
]

#: Skip a test of the bf16 engine (its AMX kernels, its update by hand) where it is not native.
needs_native_bf16 = pytest.mark.skipif(not NATIVE_BF16, reason=WHY_NOT_BF16)

#: ``(precision, by_hand)`` of every way the fast CPU engines compute: bf16 by hand and through
#: autograd, fp32 (always autograd).
FAST_ENGINES = [
    pytest.param("bf16", True, id="bf16-by_hand", marks=needs_native_bf16),
    pytest.param("bf16", False, id="bf16-autograd", marks=needs_native_bf16),
    pytest.param("fp32-fast", False, id="fp32-fast"),
]
