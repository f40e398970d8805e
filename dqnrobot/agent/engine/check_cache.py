"""The kernels' self-check outcomes (engine/checks.py), kept beside the built kernels so that a
process need not run them again (about a second of CPU in every training process, most of it the
float64 sums of ``pooled_grads``'s check: dozens of processes in a test run or a soak).

An outcome is reused only where everything it could depend on is the same, all in one key: the
built binary (its path, size and modification time: a rebuild runs the checks again), the checks'
own code, the CPU (vendor, family, model and flags: oneDNN picks kernels, and so orders of sums,
by them), torch's version and thread count (oneDNN's sums can follow the number of threads), and
every environment variable of oneDNN, ATen, OpenMP, MKL and this engine
(``ONEDNN_MAX_CPU_ISA``, ``DQNROBOT_AMX``, ...). ``dqnrobot bench verify`` never reads it: it runs
every check afresh. ``DQNROBOT_CHECK_CACHE=0`` (engine/switches.py) turns the cache off.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

import torch

from dqnrobot.agent.engine import cpuinfo, switches

#: Environment variables whose prefix may change an operator's kernel or its order of sums.
_ENV_PREFIXES = ("ONEDNN_", "DNNL_", "ATEN_", "OMP_", "MKL_", "KMP_", "DQNROBOT_")
_CODE = [Path(__file__).with_name(n) for n in ("checks.py", "rmsprop.py", "kernels.py")]


def cache_key(binary: Path) -> str:
    """What the checks' outcomes on ``binary`` (the loaded kernels) depend on, as one digest."""
    st = binary.stat()
    parts = [
        f"{binary.resolve()} {st.st_size} {st.st_mtime_ns}",
        *(hashlib.sha1(p.read_bytes()).hexdigest() for p in _CODE),
        cpuinfo.cpu_identity(),
        " ".join(sorted(cpuinfo.cpu_flags())),
        f"torch {torch.__version__} threads {torch.get_num_threads()}",
        *sorted(f"{k}={v}" for k, v in os.environ.items() if k.startswith(_ENV_PREFIXES)),
    ]
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


def saved_path(binary: Path | None) -> Path | None:
    """Where the outcomes for ``binary`` under today's key live; None where the cache is off or
    no binary is loaded."""
    if binary is None or not switches.on("DQNROBOT_CHECK_CACHE") or not binary.is_file():
        return None
    return binary.with_name(f"checks-{cache_key(binary)}.json")


def load(path: Path | None, names: set[str]) -> dict[str, str] | None:
    """The outcomes saved at ``path`` (:func:`saved_path`), if they cover exactly ``names``."""
    if path is None:
        return None
    try:
        results = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = isinstance(results, dict) and set(results) == names
    return {str(k): str(v) for k, v in results.items()} if ok else None


def save(path: Path | None, results: dict[str, str]) -> None:
    """Keep ``results`` at ``path`` (atomically; a folder that cannot be written is skipped)."""
    if path is None:
        return
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with contextlib.suppress(OSError):
        tmp.write_text(json.dumps(results, indent=1, sort_keys=True))
        os.replace(tmp, path)
    tmp.unlink(missing_ok=True)
