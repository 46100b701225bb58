"""Process-wide settings of the machine a run uses (torch threads, glibc malloc's handling of freed memory), and what
the machine was doing while a benchmark ran: its description and the CPU time its hypervisor took (steal)."""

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


def cpu_ticks() -> tuple[int, int] | None:
    """(stolen, total) CPU time of all CPUs since boot, in clock ticks (``/proc/stat``'s first line); None where
    there is no such file (not Linux).

    Steal is the time a virtual CPU was ready to run but its hypervisor ran another guest: on a shared 2-core
    virtual machine it is why the same benchmark runs at a third or at twice the speed within minutes.
    """
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    # user nice system idle iowait irq softirq steal (guest time is counted in user)
    ticks = [int(x) for x in fields[1:9]] + [0] * max(0, 9 - len(fields))
    return ticks[7], sum(ticks)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None = None) -> float | None:
    """The share of CPU time stolen between two :func:`cpu_ticks` readings (``after`` defaults to now), 0-1;
    None where either is missing or no tick passed (a clock tick is 10 ms: read over a second or more)."""
    after = cpu_ticks() if after is None else after
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


def steal_text(share: float | None) -> str:
    """A steal share for a table: ``12.3%``, or ``-`` where it could not be read."""
    return "-" if share is None else f"{100 * share:.1f}%"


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
