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

import functools
import os
import platform
import subprocess
from typing import Any

import torch


def _run(argv: list[str]) -> str | None:
    """What a short system command prints (in the C locale), else None."""
    try:
        done = subprocess.run(argv, capture_output=True, text=True, errors="replace", timeout=5, check=False,
                              env={**os.environ, "LC_ALL": "C"})  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def cpu_model_from_cpuinfo(text: str, lscpu: str | None = None) -> str | None:
    """The processor's name from the text of a Linux ``/proc/cpuinfo``: its ``model name`` (x86
    and most others). An aarch64 kernel writes there only the core's ``CPU implementer`` and
    ``CPU part`` numbers; their names (``ARM Neoverse-N1``) come from ``lscpu``, the text that
    util-linux's ``lscpu`` prints (its ``Vendor ID`` and ``Model name``: util-linux keeps the
    table of Arm part numbers, so this module does not copy it), else the numbers themselves
    (``implementer 0x41 part 0xd0c``). None where neither is there."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if sep and value and key not in fields:  # the first processor's entry
            fields[key] = value
    if fields.get("model name"):
        return fields["model name"]
    if "CPU part" not in fields:
        return fields.get("Hardware") or fields.get("cpu model") or None
    vendors: list[str] = []
    models: list[str] = []  # one per kind of core (big.LITTLE: Cortex-A55 and Cortex-A76)
    for line in (lscpu or "").splitlines():
        key, sep, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if sep and value and value != "-":
            found = {"Vendor ID": vendors, "Model name": models}.get(key)
            if found is not None and value not in found:
                found.append(value)
    if models:
        return " ".join(filter(None, [vendors[0] if len(set(vendors)) == 1 else None, " + ".join(models)]))
    return f"implementer {fields.get('CPU implementer', '?')} part {fields['CPU part']}"


def _sysctl_brand() -> str | None:
    """macOS's name of its processor (``Apple M2``, ``Intel(R) Core(TM) i7-...``), else None."""
    return (_run(["sysctl", "-n", "machdep.cpu.brand_string"]) or "").strip() or None


def _windows_brand() -> str | None:
    """Windows's name of its processor (the registry's ``ProcessorNameString``), else None."""
    try:
        import winreg  # only on Windows

        with winreg.OpenKey(winreg.HKEY_LOCAL_MACHINE, r"HARDWARE\DESCRIPTION\System\CentralProcessor\0") as key:
            return str(winreg.QueryValueEx(key, "ProcessorNameString")[0]).strip() or None
    except (ImportError, OSError):
        return None


@functools.cache  # one processor per process; lscpu and sysctl are subprocesses
def cpu_model() -> str:
    """The processor's marketing name: on Linux from ``/proc/cpuinfo``
    (:func:`cpu_model_from_cpuinfo`), on macOS from ``sysctl``, on Windows from the registry;
    else what :func:`platform.processor` or :func:`platform.machine` says; else ``"unknown"``."""
    name = None
    system = platform.system()
    if system == "Darwin":
        name = _sysctl_brand()
    elif system == "Windows":
        name = _windows_brand()
    else:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
                text = handle.read()
        except OSError:
            text = ""
        name = cpu_model_from_cpuinfo(text)
        if name and name.startswith("implementer "):  # aarch64: lscpu knows the names
            name = cpu_model_from_cpuinfo(text, lscpu=_run(["lscpu"]))
    return name or platform.processor() or platform.machine() or "unknown"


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
