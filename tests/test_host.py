"""The host allocator setting: on glibc, memory freed by one large allocation is reused by the
next without faulting its pages in again."""

import ctypes
import resource
import sys

import pytest

from autoavatar_jax.host import allocator_choice, keep_freed_host_memory

BLOCK_BYTES = 64 << 20


def _faults_filling_a_block(libc):
    # malloc itself, not numpy, whose large arrays ask for transparent huge pages.
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = libc.malloc(BLOCK_BYTES)
    assert block
    ctypes.memset(block, 1, BLOCK_BYTES)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    libc.free(block)
    return faults


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_block_is_reused_without_faulting_its_pages_again():
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    assert keep_freed_host_memory()
    _faults_filling_a_block(libc)
    # Left to glibc's defaults, a 64 MB block is an mmap of its own, faulted in afresh (16384
    # pages) every time.
    assert _faults_filling_a_block(libc) < 0.05 * BLOCK_BYTES / resource.getpagesize()


def test_the_default_allocator_can_be_asked_for():
    assert allocator_choice(["benchmarks/train_step.py", "--default-allocator"]) == "default"
