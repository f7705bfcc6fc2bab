"""Keep freed memory in the process instead of handing it back to the OS (glibc only).

glibc's malloc serves a block of 128 KiB or more with ``mmap`` and gives the memory back when the
block is freed (or trims the heap top once 128 KiB lie free there). Every imagined step of the EFE
rollout allocates and frees a few dozen such tensors (a 32 × 8 × 60 × 80 float map is 4.9 MB),
so every step page-faults the same memory back in and the kernel zeroes it again: measured
380,000 minor page faults and 0.55 s of system time in one cpu-preset EFE call (one thread),
none of them once freed blocks are kept (``benchmarks/decision.py`` counts them). The numbers
computed are the same; the cost is that the process keeps its peak working set.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # <malloc.h>
_DEFAULT = 128 * 1024  # glibc's initial thresholds


@functools.cache
def _libc():
    name = ctypes.util.find_library("c")
    lib = ctypes.CDLL(name) if name else None
    return lib if lib is not None and hasattr(lib, "mallopt") else None


def retain_freed_memory(enable: bool = True, mmap_mb: int = 256, trim_mb: int = 512) -> bool:
    """Blocks under ``mmap_mb`` come from the heap, and the heap is trimmed only when more than
    ``trim_mb`` lie free at its top. ``enable`` False sets glibc's initial thresholds back
    (128 KiB, fixed: glibc's own raising of the mmap threshold after frees stays off), which is
    what a benchmark of the code before this setting runs with. False where there is no glibc
    ``mallopt`` (then nothing changed)."""
    lib = _libc()
    if lib is None:
        return False
    mmap, trim = (mmap_mb << 20, trim_mb << 20) if enable else (_DEFAULT, _DEFAULT)
    return bool(lib.mallopt(_M_MMAP_THRESHOLD, mmap)) and bool(lib.mallopt(_M_TRIM_THRESHOLD, trim))
