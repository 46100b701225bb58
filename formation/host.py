"""Process-wide settings of the machine a run uses: torch threads and glibc malloc's handling of freed memory."""

from __future__ import annotations

import ctypes
import os
import platform
import warnings
from pathlib import Path

import torch

from formation.config import SimConfig

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
"""glibc ``mallopt`` parameters (malloc.h)."""
MMAP_THRESHOLD = 32 << 20
"""Allocations below this many bytes come from the heap (glibc's largest allowed value on 64-bit)."""


def retain_freed_memory() -> bool:
    """Make glibc malloc keep freed memory for the next allocations instead of returning it to the kernel.

    By default glibc serves large blocks (above a threshold that adapts between 128 KiB and 32 MiB) with their own
    ``mmap`` and gives them back on ``free``, and trims the heap's top when it grows past twice that threshold.
    A PPO iteration allocates and frees activations of several MiB hundreds of times, so each is faulted in page
    by page again: 23-60 k page faults per PPO update at 4096 envs here. With the threshold fixed at 32 MiB and
    no trimming, the update faults no page after the first iterations; the cost is a resident size that stays
    at the run's peak. Returns True when both settings took, False where the C library is not glibc (nothing
    changed) or where glibc refused one of them.
    """
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def apply(sim: SimConfig) -> None:
    """``sim.threads`` (torch intra-op threads; 0 keeps torch's default) and ``sim.retain_memory`` (a warning where
    it cannot be applied)."""
    if sim.threads:
        torch.set_num_threads(sim.threads)
    if sim.retain_memory and not retain_freed_memory():
        warnings.warn("sim.retain_memory: glibc's mallopt is not available here; malloc runs with its defaults",
                      stacklevel=2)


def describe() -> str:
    """The machine a benchmark ran on, for its header: CPU model, cores, the vector instructions torch's kernels
    use here (``torch.backends.cpu.get_cpu_capability()``: AVX2, AVX512, ...; compiled code follows the CPU too,
    so figures of one day compare with another's only on the same kind), torch and Python versions, load."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = f", load average {os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else ""
    return (f"{model}, {os.cpu_count()} CPUs, {torch.backends.cpu.get_cpu_capability()} kernels, torch "
            f"{torch.__version__}, python {platform.python_version()}{load}")
