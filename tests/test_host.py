"""The host allocator setting: on glibc, memory freed by one large allocation is reused by the
next without faulting its pages in again; the commands set it when they start, not when they
are imported."""

import ctypes
import os
import resource
import subprocess
import sys
from pathlib import Path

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


COMMANDS = ("experiments.dfaust", "experiments.animate", "autoavatar_jax.train", "autoavatar_jax.data.prepare")


def test_importing_the_commands_neither_sets_the_allocator_nor_starts_jax():
    """Each command sets the allocator at the start of its main(), which is early enough only
    while importing its module leaves XLA's backend (and its threads) unstarted."""
    script = "\n".join([
        "import autoavatar_jax.host as host",
        "calls = []",
        "host.keep_freed_host_memory = lambda: calls.append(1)",
        *(f"import {module}" for module in COMMANDS),
        "from jax._src import xla_bridge",
        "print(len(calls), xla_bridge.backends_are_initialized())",
    ])
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=root,
                            env={**os.environ, "PYTHONPATH": str(root)}, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["0", "False"]
