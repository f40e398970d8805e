"""What this CPU computes natively, as the engine's choices see it: its model name and the
instruction sets that decide the engine (:data:`FEATURES`), less those that the ISA caps of
oneDNN and ATen (``ONEDNN_MAX_CPU_ISA``, ``ATEN_CPU_CAPABILITY``) or ``DQNROBOT_AMX=0`` hide, so
that an AMX machine can exercise what an AVX2 machine does.
"""

from __future__ import annotations

import contextlib
import os
import platform
from functools import cache
from pathlib import Path

from dqnrobot.agent.engine import switches

#: The features that decide the engine, in the order ``bench train`` prints them: cpuinfo flag
#: (x86 "flags", aarch64 "Features") -> the name users know.
FEATURES = {
    "amx_bf16": "AMX-BF16",
    "avx512_bf16": "AVX512-BF16",
    "avx512f": "AVX-512",
    "avx2": "AVX2",
    "fma": "FMA",
    "asimd": "NEON",
    "bf16": "ARM-BF16",
}
# oneDNN's ISA names from the widest down; a cap below "avx512_core_amx" hides AMX, a cap
# below "avx512_core" hides AVX-512 (oneDNN docs, ONEDNN_MAX_CPU_ISA).
_ONEDNN_WITH_AMX = ("avx512_core_amx", "avx512_core_amx_fp16", "avx10_1_512_amx", "all", "default")


@cache
def cpu_flags() -> frozenset[str]:
    """The CPU's instruction-set flags as ``/proc/cpuinfo`` lists them (x86 "flags", aarch64
    "Features"), uncapped; empty where it cannot be read."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "Model name", "Hardware")):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def cpu_identity() -> str:
    """The CPU's model name with what tells apart CPUs of one name (a VM's "Intel(R) Xeon(R)
    Processor" may be an Ice Lake or a Sapphire Rapids): x86 ``family F model M``, aarch64
    ``implementer 0xI part 0xP``, from ``/proc/cpuinfo``'s first processor."""
    fields: dict[str, str] = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip():
                if fields:
                    break  # the first processor's block is enough
                continue
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    keys = (("cpu family", "family"), ("model", "model"), ("CPU implementer", "implementer"))
    parts = [f"{name} {fields[key]}" for key, name in keys if key in fields]
    if "CPU part" in fields:
        parts.append(f"part {fields['CPU part']}")
    return f"{cpu_model()} ({' '.join(parts)})" if parts else cpu_model()


def cpu_features() -> dict[str, bool]:
    """Each of :data:`FEATURES` (by its user-facing name): present on this CPU and not capped by
    ``ONEDNN_MAX_CPU_ISA`` / ``ATEN_CPU_CAPABILITY`` / ``DQNROBOT_AMX=0``."""
    flags = cpu_flags()
    have = {name: flag in flags for flag, name in FEATURES.items()}
    if platform.machine() in ("aarch64", "arm64"):
        have["NEON"] = True  # every aarch64 CPU has Advanced SIMD
    onednn = os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", "")).lower()
    aten = os.environ.get("ATEN_CPU_CAPABILITY", "").lower()
    capped_below_avx512 = (onednn and not onednn.startswith("avx512")) or aten in (
        "avx2",
        "default",
    )
    if (onednn and onednn not in _ONEDNN_WITH_AMX) or capped_below_avx512:
        have["AMX-BF16"] = False
    if capped_below_avx512:
        have["AVX-512"] = have["AVX512-BF16"] = False
    if not switches.on("DQNROBOT_AMX"):
        have["AMX-BF16"] = False
    return have
