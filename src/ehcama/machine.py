"""What a run ran on: the processor, torch's CPU kernels, the thread count, the GPU.

Recorded in every run directory (``config.json``, and one line of ``train.log`` at every start
and resume) and in each piece of an experiment's record, because the same seed gives the same
numbers only on the same kind of processor: torch picks its CPU kernels by the instruction
set it finds (``torch.backends.cpu.get_cpu_capability()``: AVX2 on one machine, AVX-512 on
another), and kernels of different widths sum in different orders, so a run restarted on
another processor can differ from the first in the last digits (seen in this project: the
converged grid's N = 50 HAMA seed 2, restarted on an AVX2 processor, matched its first row from
an earlier machine to the 7th digit of one metric and all digits of the others). Nothing here
identifies the machine itself (no host name, no path). The huge-page settings change the speed,
never the numbers.
"""

from __future__ import annotations

import os
import platform
from typing import Any

import torch


def cpu_model() -> str:
    """The processor's marketing name (``model name`` of ``/proc/cpuinfo`` on Linux), else
    what :func:`platform.processor` says, else ``"unknown"``."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _chosen(path: str) -> str | None:
    """The bracketed choice of a ``/sys`` setting (``always [madvise] never``), else None."""
    try:
        with open(path, encoding="ascii", errors="replace") as handle:
            text = handle.read()
    except OSError:
        return None
    chosen = [word.strip("[]") for word in text.split() if word.startswith("[")]
    return chosen[0] if chosen else None


def huge_pages() -> str | None:
    """The kernel's transparent huge page mode (``always``, ``madvise`` or ``never``; None where
    there is none to read): with ``THP_MEM_ALLOC_ENABLE=1`` (see ``ehcama/__init__.py``) torch
    puts large tensors on huge pages unless it is ``never``."""
    return _chosen("/sys/kernel/mm/transparent_hugepage/enabled")


def usable_cpus() -> int | None:
    """The CPUs this process may run on (its affinity mask), where the platform says."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count()


def describe_machine(device: str | torch.device = "cpu") -> dict[str, Any]:
    """The processor, torch's CPU kernel set, logical and usable CPUs, torch's intra-op threads
    now, the huge-page variable for torch's allocator (its value now: torch read it when it was
    imported) and the kernel's huge-page settings, and (on CUDA) the GPU's name."""
    info: dict[str, Any] = {
        "cpu": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "logical_cpus": os.cpu_count(),
        "usable_cpus": usable_cpus(),
        "threads": torch.get_num_threads(),
        "thp_mem_alloc": os.environ.get("THP_MEM_ALLOC_ENABLE"),
        "huge_pages": huge_pages(),
        "huge_pages_defrag": _chosen("/sys/kernel/mm/transparent_hugepage/defrag"),
        "os": platform.system(),
        "python": platform.python_version(),
    }
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError):  # not a device name ("auto"): a CPU description only
        return info
    if device.type == "cuda" and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def machine_line(info: dict[str, Any]) -> str:
    """``describe_machine`` in a few words for a log line: ``AMD EPYC (AVX2), 1 thread``."""
    threads = info.get("threads")
    text = f"{info.get('cpu', 'unknown')} ({info.get('cpu_capability', '?')}), {threads} thread{'s' if threads != 1 else ''}"
    return f"{text}, {info['gpu']}" if info.get("gpu") else text
