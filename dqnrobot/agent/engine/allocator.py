"""Keep freed memory in the process instead of handing it back to the OS after every update.

One minibatch update allocates and frees a few MB of activations and gradients. glibc's malloc
serves blocks that large from fresh ``mmap`` pages, or trims them off the heap when they are
freed, so every update would fault in hundreds of new pages (and find cold caches after them).
With a high mmap and trim threshold the same memory is reused from one update to the next; the
cost is that the process keeps its peak heap (tens of MB) until it exits. The CPU engine sets
this when it is made; docs/choices/speed.md has the measurements.

Only glibc has these knobs (``mallopt``); elsewhere this does nothing.
"""

from __future__ import annotations

import ctypes
import sys

#: glibc's mallopt parameter numbers (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks below this come from the heap, not mmap (glibc's own maximum for the dynamic threshold).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free memory at the top of the heap is returned to the OS only beyond this much.
TRIM_THRESHOLD = 1024 * 1024 * 1024

_done = False


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); True when it applied."""
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, ...): leave the allocator alone
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok
    _done = ok
    return ok
