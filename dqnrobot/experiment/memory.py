"""How much memory a run will take, from its config alone, and whether the machine has it.

A run's process holds, at its peak (the checkpoint after its last test, when the replay memory
is as full as it gets):

- **the process itself** (:data:`PROCESS_BYTES`): Python, torch, the engine's kernels and
  oneDNN's buffers, the worlds' libraries, measured as the peak RSS of a run too small to hold
  anything else (the replay memory of 64 transitions, minibatches of 4);
- **the replay memory** (:mod:`dqnrobot.agent.replay`): each camera frame once, 30 x 50 bytes,
  in a ring of ``capacity x 1.05 + 3`` frames, and 18 bytes a transition (3 int32 frame numbers,
  the action, the reward, the terminal flag). Its arrays are zeroed pages that the kernel hands
  out when first written, so what counts is what the run stores: ``min(capacity, total_steps)``
  transitions, with one frame each and 5 % more for the episodes' first frames;
- **its copy in a checkpoint**: ``ReplayMemory.state_dict`` gathers the live frames and rows into
  new arrays while the checkpoint is written, the same bytes again;
- **the target cache** (the CPU engine's ``TargetValueCache``): 8 bytes a transition of capacity
  (``np.full`` writes every one) and 16 bytes a stored one (its 4 Q-values);
- **the networks and the optimiser**: online, target (and the best target with best-target
  reuse), the flat parameters, gradients, bf16 copies and RMSProp's averages, 32 bytes a
  parameter;
- **a minibatch**: its states and the activations of one update, ``batch_size`` x
  :data:`ACTIVATION_BYTES` (measured);
- **the course**: its floor picture (3 bytes a pixel), once for the course and once for each of
  the 2 worlds a run holds at once (training, and a test or probe run's: each camera pads a
  copy); measured 40 MB more for a 30 m arena's 27 MB picture than for the paper's;
- **Profit Sharing's buffer** (K transitions of 2 states) and **a test run's trajectory rows**
  (one dict a step, until they are written).

The replay memory, the target cache, the networks, the buffer and the course stay for the whole
run; the checkpoint's copy, a minibatch's activations and a test run's rows come and go at
different moments, so the peak counts the largest of them. The estimate is compared with the
memory the machine has available (``MemAvailable`` of ``/proc/meminfo``, or a container's
cgroup limit when that is lower); ``--jobs`` runs at a time with the sum of as many runs (and
the driver process, :data:`DRIVER_BYTES`). A replay memory also reserves its whole capacity
at once (address space, not yet memory): more than the machine can ever back fails when the
run starts (``MemoryError``), so that is checked too (:func:`reservable_memory`).

tests/test_memory_estimate.py checks the estimate against the measured peak RSS of real runs
(docs/reliability.md quotes the numbers).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from dqnrobot.config import Config
from dqnrobot.errors import DqnRobotError

MB = 1 << 20
GB = 1 << 30

#: The process of a CPU-engine run ("bf16", "fp32-fast", the default "auto") before its run's own
#: arrays: measured 510-538 MB peak RSS for a run of 64 transitions (Intel Xeon, fp32-fast,
#: torch 2.13), rounded up; a process that runs the kernels' self-checks, as the first on a
#: machine does (later ones reuse their outcomes, engine/check_cache.py, and peak lower). The
#: largest measured, so that no CPU's run is under-counted: the AMD EPYC Zen 3's process is
#: ~120 MB smaller (docs/reliability.md).
PROCESS_BYTES = 550 * MB
#: The same for the plain PyTorch engine (``precision = "fp32"``): measured 481 MB.
PLAIN_PROCESS_BYTES = 500 * MB
#: The driver of ``--jobs N`` > 1 (it imports no torch; its workers train): measured 94 MB.
DRIVER_BYTES = 100 * MB
#: Address space a run's process maps besides its run's arrays (VmPeak 905 MB measured), for a
#: ``ulimit -v`` (RLIMIT_AS) limit.
PROCESS_ADDRESS_SPACE = 1536 * MB
#: One minibatch state of the update: measured from batches of 1,024 (190 MB more than of 4 for
#: the CPU engine, 514 MB more for plain autograd), per state, rounded up.
ACTIVATION_BYTES = 200_000
PLAIN_ACTIVATION_BYTES = 520_000

#: The replay memory's layout (dqnrobot.agent.replay.ReplayMemory at the env's 30 x 50 frames).
FRAME_BYTES = 30 * 50
STACK = 2
FRAME_HEADROOM = 0.05
#: Bytes a transition's row: ``stack + 1`` int32 frame numbers, uint8 action, float32 reward,
#: bool terminal flag.
ROW_BYTES = (STACK + 1) * 4 + 1 + 4 + 1
#: The CPU engine's target cache: an int64 transition number per slot of capacity (written at
#: once by ``np.full``) and 4 float32 Q-values per stored transition.
CACHE_SLOT_BYTES = 8
CACHE_VALUE_BYTES = 4 * 4
#: Temporaries of a cache fill (transition numbers, their slots, the mask): per stored transition.
CACHE_FILL_BYTES = 40
#: The Q-network's parameters (dqnrobot.agent.network.QNetwork at 2 x 30 x 50 in, 4 actions out:
#: tests/test_memory_estimate.py counts them).
NETWORK_PARAMETERS = 185_668
#: Bytes a parameter for the networks and the optimiser (see the module docstring).
BYTES_PER_PARAMETER = 32
#: Profit Sharing's buffer: two uint8 states and their tuple a transition.
SHARING_BYTES = 2 * STACK * FRAME_BYTES + 300
#: A test run's trajectory row: a dict of 14 values (trajectories.csv's columns).
TRAJECTORY_ROW_BYTES = 1000
#: Worlds a run holds at once (training, and a test or probe run's); each camera pads a copy of
#: the floor picture.
WORLDS = 2


@dataclass(frozen=True)
class Estimate:
    """One run's memory, by part.

    Attributes:
        steady: the parts held for the whole run (bytes each), the process first.
        passing: the parts that come and go (bytes each); the peak has the largest of them.
        reserved: the address space its arrays take at once, at their full capacity (bytes).
    """

    steady: dict[str, int]
    passing: dict[str, int]
    reserved: int

    @property
    def peak(self) -> int:
        """The estimated peak resident memory of the run's process (bytes)."""
        return sum(self.steady.values()) + max(self.passing.values(), default=0)

    def largest(self) -> str:
        """The name of the largest part after the process itself."""
        parts = {**self.steady, **self.passing}
        parts.pop("process", None)
        return max(parts, key=lambda k: parts[k])

    def describe(self, parts: int = 3) -> str:
        """``"0.86 GB (process 0.55 GB, replay memory 0.16 GB, its checkpoint copy 0.16 GB)"``:
        the peak and its largest parts."""
        every = {**self.steady, **self.passing}
        top = sorted(every.items(), key=lambda kv: -kv[1])[:parts]
        return f"{size(self.peak)} ({', '.join(f'{k} {size(v)}' for k, v in top)})"


def size(n: float) -> str:
    """Bytes as a message says them: ``"651 MB"``, ``"1.60 GB"``, ``"1.5 TB"``."""
    if n >= 1 << 40:
        return f"{n / (1 << 40):.1f} TB"
    if n >= GB:
        return f"{n / GB:.2f} GB"
    return f"{n / MB:.0f} MB"


def _cpu_engine(config: Config) -> bool:
    # The CPU engine (and its target cache) trains every CPU run but precision = "fp32"; a GPU
    # run is plain PyTorch. device = "auto" counts as the CPU (the larger estimate): telling
    # whether it finds a GPU would import torch into the driver.
    return config.precision != "fp32" and config.device != "cuda"


def estimate_run(config: Config, floor_bytes: int = 300 * 300 * 3) -> Estimate:
    """The memory one run of ``config`` takes at its peak.

    Args:
        config: the run's config.
        floor_bytes: its course's floor picture (``Track.floor.nbytes``; default: a 3 m arena's).

    Returns:
        The estimate, by part (the module docstring says what each is).
    """
    cpu = _cpu_engine(config)
    capacity = config.replay_capacity
    stored = min(capacity, config.total_steps)
    frame_capacity = capacity + int(capacity * FRAME_HEADROOM) + STACK + 1
    frames = min(frame_capacity, math.ceil(stored * (1 + FRAME_HEADROOM)) + STACK + 1)
    replay = frames * FRAME_BYTES + stored * ROW_BYTES
    nets = 3 if config.best_target_reuse else 2
    steady = {
        "process": PROCESS_BYTES if cpu else PLAIN_PROCESS_BYTES,
        "replay memory": replay,
        "target cache": (capacity * CACHE_SLOT_BYTES + stored * CACHE_VALUE_BYTES) if cpu else 0,
        "networks and optimiser": NETWORK_PARAMETERS * (BYTES_PER_PARAMETER + 4 * (nets - 2)),
        "course": floor_bytes * (1 + WORLDS),
    }
    if config.profit_sharing:
        held = min(config.ps_k, config.train_max_steps, config.total_steps)
        steady["Profit Sharing buffer"] = held * SHARING_BYTES
    activations = ACTIVATION_BYTES if cpu else PLAIN_ACTIVATION_BYTES
    passing = {
        "its checkpoint copy": replay,
        "a minibatch update": config.batch_size * activations
        + (stored * CACHE_FILL_BYTES if cpu else 0),
        "a test run's rows": config.test_max_steps * TRAJECTORY_ROW_BYTES,
    }
    reserved = frame_capacity * FRAME_BYTES + capacity * ROW_BYTES
    if cpu:
        reserved += capacity * (CACHE_SLOT_BYTES + CACHE_VALUE_BYTES)
    return Estimate(steady, passing, reserved + config.batch_size * activations)


# --- what the machine has ----------------------------------------------------------------------


def _meminfo(path: Path = Path("/proc/meminfo")) -> dict[str, int]:
    """``/proc/meminfo``'s fields in bytes ({} where there is none)."""
    out: dict[str, int] = {}
    try:
        text = path.read_text()
    except OSError:
        return out
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        parts = rest.split()
        if parts and parts[0].isdigit():
            out[key] = int(parts[0]) * (1024 if parts[1:] == ["kB"] else 1)
    return out


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # "max" (v2's no limit) reads None


def _stat_field(path: Path, key: str) -> int:
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key and value.strip().isdigit():
                return int(value)
    except OSError:
        pass
    return 0


def _cgroup_available(root: Path = Path("/sys/fs/cgroup")) -> int | None:
    """What this process's cgroup (a container's limit) still lets it have, or None for no
    limit: the limit less the usage, page cache that can be dropped counted as free."""
    # v2: one hierarchy; this process's group from /proc/self/cgroup's "0::/path" line.
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        lines = []
    group = next((ln.split("::", 1)[1] for ln in lines if ln.startswith("0::")), None)
    found: list[int] = []
    if group is not None and (root / "cgroup.controllers").is_file():
        d = root / group.lstrip("/")
        while True:  # a limit set on a parent group holds for its children too
            limit = _read_int(d / "memory.max")
            used = _read_int(d / "memory.current")
            if limit is not None and used is not None:
                cache = _stat_field(d / "memory.stat", "inactive_file")
                found.append(limit - used + cache)
            if d == root or root not in d.parents:
                break
            d = d.parent
    # v1: the memory controller's own mount, as a container sees its group.
    v1 = root / "memory"
    limit = _read_int(v1 / "memory.limit_in_bytes")
    used = _read_int(v1 / "memory.usage_in_bytes")
    if limit is not None and used is not None and limit < 1 << 60:  # ~2**63: no limit
        found.append(limit - used + _stat_field(v1 / "memory.stat", "total_inactive_file"))
    return max(0, min(found)) if found else None


@dataclass(frozen=True)
class Available:
    """Memory a new process can have now.

    Attributes:
        bytes: how much.
        source: where the number comes from, for messages.
    """

    bytes: int
    source: str


def available_memory() -> Available | None:
    """The memory available for new processes: Linux's ``MemAvailable`` (free memory plus the
    page cache and buffers that can be dropped), lowered to a cgroup's limit where this process
    runs in one (a container); elsewhere the free pages ``sysconf`` reports (a lower bound);
    None where neither can be read."""
    info = _meminfo()
    found: Available | None = None
    if "MemAvailable" in info:
        found = Available(info["MemAvailable"], "MemAvailable")
    else:
        try:
            pages, page = os.sysconf("SC_AVPHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):  # no such name here (macOS, Windows)
            pages = page = -1
        if pages > 0 and page > 0:
            found = Available(pages * page, "free memory")
    cgroup = _cgroup_available()
    if cgroup is not None and (found is None or cgroup < found.bytes):
        found = Available(cgroup, "the cgroup's memory limit")
    return found


def reservable_memory() -> Available | None:
    """The most address space one new process can reserve for its arrays: what the kernel's
    overcommit rule lets one allocation have (heuristic, the default: no more than its memory
    and swap; strict: what is left of its commit limit; always: no bound), and less than a
    ``ulimit -v`` (RLIMIT_AS) leaves beside the process's own mappings. None: no bound known."""
    info = _meminfo()
    found: Available | None = None
    mode = _read_int(Path("/proc/sys/vm/overcommit_memory"))
    if mode == 2 and "CommitLimit" in info and "Committed_AS" in info:
        found = Available(info["CommitLimit"] - info["Committed_AS"], "the commit limit left")
    elif mode != 1 and "MemTotal" in info:
        found = Available(info["MemTotal"] + info.get("SwapTotal", 0), "its memory and swap")
    try:
        import resource  # POSIX only
    except ImportError:
        return found
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        left = max(0, soft - PROCESS_ADDRESS_SPACE)
        if found is None or left < found.bytes:
            found = Available(left, "ulimit -v, beside the process's own mappings")
    return found


# --- the checks --------------------------------------------------------------------------------

#: The setting to lower when a part is too large, for the messages.
_REMEDY = {
    "replay memory": "replay_capacity",
    "its checkpoint copy": "replay_capacity",
    "target cache": "replay_capacity",
    "a minibatch update": "batch_size",
    "a test run's rows": "test_max_steps",
    "Profit Sharing buffer": "ps_k",
    "course": "the course's arena",
}
IGNORE_HINT = "--ignore-memory runs it anyway"


@dataclass(frozen=True)
class RunMemory:
    """One run to check: how messages name it, and its estimate."""

    key: str
    estimate: Estimate


def check_fits(runs: Sequence[RunMemory]) -> None:
    """Refuse, in one line, a run whose arrays the machine can never reserve or whose peak is
    more than the memory available now.

    Raises:
        DqnRobotError: naming the run, its estimate and what the machine has.
    """
    if not runs:
        return
    reserving = max(runs, key=lambda r: r.estimate.reserved)
    room = reservable_memory()
    if room is not None and reserving.estimate.reserved > room.bytes:
        raise DqnRobotError(
            f"{reserving.key}: its replay memory and target cache reserve "
            f"{size(reserving.estimate.reserved)} at once, more than this machine can give one "
            f"process ({size(room.bytes)}: {room.source}); lower replay_capacity ({IGNORE_HINT})"
        )
    largest = max(runs, key=lambda r: r.estimate.peak)
    available = available_memory()
    if available is not None and largest.estimate.peak > available.bytes:
        remedy = _REMEDY.get(largest.estimate.largest(), "replay_capacity")
        raise DqnRobotError(
            f"{largest.key} needs an estimated {largest.estimate.describe()} at its peak, more "
            f"than the {size(available.bytes)} of memory available ({available.source}); "
            f"lower {remedy} ({IGNORE_HINT})"
        )


def fit_jobs(runs: Sequence[RunMemory], jobs: int) -> tuple[int, str | None]:
    """How many of ``runs`` may train at once in local processes: ``jobs``, or fewer when that
    many of the largest would need more memory than is available.

    Args:
        runs: the runs to train (at least one), each already found to fit alone.
        jobs: the runs at a time asked for (``--jobs``, or the backend's default), >= 1.

    Returns:
        (runs at a time, a line saying why fewer, or None when ``jobs`` fit).
    """
    available = available_memory()
    if available is None or jobs <= 1 or not runs:
        return jobs, None
    peaks = sorted((r.estimate.peak for r in runs), reverse=True)

    def need(n: int) -> int:  # n > 1 runs in worker processes, beside the driver
        return DRIVER_BYTES + sum(peaks[:n]) if n > 1 else peaks[0]

    if need(jobs) <= available.bytes:
        return jobs, None
    fit = 1
    while fit + 1 < jobs and need(fit + 1) <= available.bytes:
        fit += 1
    each = size(peaks[0]) if peaks[0] == peaks[-1] else f"up to {size(peaks[0])}"
    return fit, (
        f"{jobs} runs at a time would need an estimated {size(need(jobs))} ({each} each), "
        f"{size(available.bytes)} is available ({available.source}): running {fit} at a time"
    )
