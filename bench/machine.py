"""What a benchmark ran on: CPU model and cores, load, library versions, thread settings."""

from __future__ import annotations

import importlib.metadata
import logging
import os
import platform
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["machine_info", "machine_line", "load_average", "versions", "peak_rss_mb", "rss_mb", "largest_mappings"]

_DISTS = ("ugotme", "numpy", "onnxruntime", "opencv-python-headless", "tokenizers", "pyzmq", "torch",
          "transformers", "onnx", "facenet-pytorch")


def load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (float("nan"),) * 3


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in _DISTS:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def machine_info() -> dict[str, Any]:
    """CPU model, ISA flags and the int8 kernel onnxruntime picks there, logical cores (all and
    usable by this process), memory, OS, load averages."""
    from ugotme.runtime.bundle.cpu import this_cpu

    cpu = this_cpu()
    mem_total = 0.0
    try:
        for line in Path("/proc/meminfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("MemTotal:"):
                mem_total = int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return {"cpu_model": cpu.model, "cpu_isa_flags": sorted(cpu.flags), "int8_kernel": cpu.kernel.value,
            "int8_kernel_label": cpu.kernel.label, "logical_cores": os.cpu_count() or 0, "usable_cores": cpu.cores,
            "memory_mb": round(mem_total, 1), "platform": platform.platform(),
            "load_average_1_5_15": [round(x, 2) for x in load_average()]}


def machine_line(info: dict[str, Any]) -> str:
    """One line for a table header: where the figures below were measured."""
    return (f"Measured on {info['cpu_model']}, {info['usable_cores']} usable cores, int8 kernel "
            f"{info['int8_kernel_label']}; ISA flags: {' '.join(info['cpu_isa_flags']) or 'unknown'}")


def _status_kb(pid: int, key: str) -> float:
    """A ``VmRSS``/``VmHWM`` field of /proc/PID/status in kB (Linux); NaN where unavailable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text(encoding="utf-8").splitlines():
            if line.startswith(key + ":"):
                return float(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return float("nan")


def rss_mb(pid: int) -> float:
    """Resident set size of process ``pid`` now, in MB (1e6 bytes)."""
    return _status_kb(pid, "VmRSS") * 1024 / 1e6


def peak_rss_mb(pid: int) -> float:
    """Peak resident set size (VmHWM) of process ``pid`` since it started, in MB (1e6 bytes)."""
    return _status_kb(pid, "VmHWM") * 1024 / 1e6


def largest_mappings(pid: int, count: int = 3) -> list[dict[str, float]]:
    """The ``count`` mappings of process ``pid`` with the most resident memory (/proc/PID/smaps):
    size and RSS in MB and the mapped path ("" for anonymous memory such as numpy arrays)."""
    maps: list[dict[str, float]] = []
    current: dict = {}
    try:
        lines = Path(f"/proc/{pid}/smaps").read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return []
    for line in lines:
        head = line.split()
        if not head:
            continue
        if "-" in head[0] and not head[0].endswith(":"):  # a mapping's header line
            current = {"path": head[5] if len(head) > 5 else "", "size_mb": 0.0, "rss_mb": 0.0}
            maps.append(current)
        elif head[0] == "Size:" and current:
            current["size_mb"] = int(head[1]) * 1024 / 1e6
        elif head[0] == "Rss:" and current:
            current["rss_mb"] = int(head[1]) * 1024 / 1e6
    return sorted(maps, key=lambda m: -m["rss_mb"])[:count]
