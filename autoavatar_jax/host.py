"""The host's cores available to this process (`available_cores`), and process-wide settings
of the host's memory allocator. Nothing applies them on import: each
command calls `keep_freed_host_memory` at the start of its `main()` (`experiments.dfaust`,
`experiments.animate`, `autoavatar_jax.train`, `autoavatar_jax.data.prepare`), the benchmarks
before their imports (`allocator_choice`) and the tests in their conftest.

XLA:CPU allocates every program's temporaries afresh on each call, from the threads that run
it. glibc serves such large blocks from `mmap` or from per-thread arenas and hands them back to
the kernel when they are freed, so every step touches its hundreds of megabytes of
temporaries as new pages; where a page fault is expensive (virtual machines that return freed
pages to their host), that is a large share of a CPU training step (docs/experiments.md). One
arena grown by `sbrk` and never trimmed keeps those pages mapped from one step to the next.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# mallopt's parameters, from glibc's malloc.h. Its values are C ints: the trim threshold -1
# becomes (size_t) -1 inside glibc, i.e. never trim (a larger Python int would not fit).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -4, -8
_SETTINGS = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1), (_M_TOP_PAD, 1 << 28))


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS has one), at least 1."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def keep_freed_host_memory() -> bool:
    """Tells glibc's allocator to keep freed memory mapped for reuse (one arena, no `mmap`
    blocks, no trimming). Returns whether it applied: False off Linux or without glibc. The
    process's resident memory then stays at its peak. Call it before jax's backend starts
    (its first computation or `jax.devices()`), whose threads would keep the arenas they had
    already allocated from; importing the commands' modules does not start it
    (tests/test_host.py), so the start of a command's `main()` is early enough."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    except (OSError, AttributeError):
        return False
    return all(mallopt(option, value) == 1 for option, value in _SETTINGS)


ALLOCATOR_FLAG = "--default-allocator"


def allocator_choice(argv) -> str:
    """The benchmarks' ALLOCATOR_FLAG switch, read from argv before their imports start
    threads: 'kept' when `keep_freed_host_memory` applied, else 'default' (asked for, or not
    on glibc); recorded beside their timings."""
    return "default" if ALLOCATOR_FLAG in argv or not keep_freed_host_memory() else "kept"


def add_allocator_flag(parser) -> None:
    """Declares ALLOCATOR_FLAG on a benchmark's argparse parser, for its --help; the choice
    itself was made by `allocator_choice` before the imports."""
    parser.add_argument(ALLOCATOR_FLAG, action="store_true",
                        help="leave glibc's allocator as it is (see autoavatar_jax.host)")
