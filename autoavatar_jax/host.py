"""Process-wide settings of the host's memory allocator, applied by the command-line entry
points (the `experiments` package as it loads, `autoavatar_jax.train`'s main, the benchmarks
and the tests) before numpy and XLA start their threads.

XLA:CPU allocates every program's temporaries afresh on each call, from the threads that run
it. glibc serves such large blocks from `mmap` or from per-thread arenas and hands them back to
the kernel when they are freed, so every step touches its hundreds of megabytes of
temporaries as new pages; where a page fault is expensive (5.2 us a page in the virtual
machines this project is tested on, which return freed pages to their host), that was a third
of a CPU training step. One arena grown by `sbrk` and never trimmed keeps those pages mapped
from one step to the next.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# mallopt's parameters, from glibc's malloc.h. Its values are C ints: the trim threshold -1
# becomes (size_t) -1 inside glibc, i.e. never trim (a larger Python int would not fit).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -4, -8
_SETTINGS = ((_M_ARENA_MAX, 1), (_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, -1), (_M_TOP_PAD, 1 << 28))


def keep_freed_host_memory() -> bool:
    """Tells glibc's allocator to keep freed memory mapped for reuse (one arena, no `mmap`
    blocks, no trimming). Returns whether it applied: False off Linux or without glibc. The
    process's resident memory then stays at its peak. Call it before numpy or jax is
    imported: threads that have already allocated keep their arenas (after those imports a
    UV-64 step still faulted 38,000 to 78,000 pages instead of 900, and after jax's backend
    had started, as many as unset)."""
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
