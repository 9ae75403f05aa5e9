"""This CPU as the int8 kernels see it: model, ISA flags, cores, and which u8s8 GEMM onnxruntime picks.

onnxruntime (MLAS) chooses its int8 kernels by ISA at run time: AMX tiles, AVX-512 VNNI or AVX-VNNI
(``vpdpbusd``: u8 x s8 products summed straight into int32) where present, else AVX-512BW / AVX2
(``vpmaddubsw``: pairs of u8 x s8 products summed in int16, which saturates once a pair exceeds
32767, i.e. with full-range 8-bit weights). The same int8 graph thus computes different numbers on
different CPUs; a figure measured on one holds for its class only.
"""

from __future__ import annotations

import enum
import logging
import os
import platform
from dataclasses import dataclass
from pathlib import Path

from ugotme.runtime.bundle.manifest import CpuRecord

log = logging.getLogger(__name__)

__all__ = ["Int8Kernel", "CpuInfo", "this_cpu", "int8_kernel", "ISA_FLAGS"]

# The /proc/cpuinfo flags that decide onnxruntime's CPU kernels (int8, fp32 and bf16 paths).
ISA_FLAGS: tuple[str, ...] = ("sse4_1", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl",
                              "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16")


class Int8Kernel(enum.Enum):
    """The u8s8 GEMM onnxruntime runs on a CPU (the value is the code in manifests and JSON)."""

    AMX = "amx"
    AVX512_VNNI = "avx512_vnni"
    AVX_VNNI = "avx_vnni"
    AVX512 = "avx512"  # vpmaddubsw: saturates on full-range weights
    AVX2 = "avx2"  # vpmaddubsw: saturates on full-range weights
    OTHER = "other"  # SSE or a non-x86 CPU

    @property
    def saturates(self) -> bool:
        """True where u8 x s8 pairs are summed in int16 (full-range 8-bit weights overflow)."""
        return self in (Int8Kernel.AVX512, Int8Kernel.AVX2)

    @property
    def label(self) -> str:
        return _LABELS[self]


_LABELS = {
    Int8Kernel.AMX: "AMX (tdpbusd, int32 accumulation)",
    Int8Kernel.AVX512_VNNI: "AVX-512 VNNI (vpdpbusd, int32 accumulation)",
    Int8Kernel.AVX_VNNI: "AVX-VNNI (vpdpbusd, int32 accumulation)",
    Int8Kernel.AVX512: "AVX-512BW (vpmaddubsw, int16 pairs: saturates on full-range weights)",
    Int8Kernel.AVX2: "AVX2 (vpmaddubsw, int16 pairs: saturates on full-range weights)",
    Int8Kernel.OTHER: "generic (no AVX2)",
}


def int8_kernel(flags: set[str] | frozenset[str]) -> Int8Kernel:
    """The kernel MLAS dispatches to for these cpuinfo flags (its own order of preference)."""
    if {"amx_tile", "amx_int8"} <= flags:
        return Int8Kernel.AMX
    if "avx512_vnni" in flags and "avx512bw" in flags:
        return Int8Kernel.AVX512_VNNI
    if "avx_vnni" in flags:
        return Int8Kernel.AVX_VNNI
    if "avx512bw" in flags:
        return Int8Kernel.AVX512
    if "avx2" in flags:
        return Int8Kernel.AVX2
    return Int8Kernel.OTHER


@dataclass(frozen=True)
class CpuInfo:
    """One CPU: its model name, the ISA flags of ``ISA_FLAGS`` it has, its cores (usable here)."""

    model: str
    flags: frozenset[str]
    cores: int

    @property
    def kernel(self) -> Int8Kernel:
        return int8_kernel(self.flags)

    def record(self) -> CpuRecord:
        """The manifest/JSON form."""
        return CpuRecord(model=self.model, int8_kernel=self.kernel.value,
                         flags=sorted(self.flags), cores=self.cores)

    def describe(self) -> str:
        """One line: model, cores, int8 kernel."""
        return f"{self.model}, {self.cores} cores, int8 kernel {self.kernel.label}"


def _cpuinfo_fields(text: str) -> tuple[str, set[str]]:
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "model name" and not model:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, flags


def this_cpu() -> CpuInfo:
    """The CPU this process runs on (Linux: /proc/cpuinfo; elsewhere the model name alone)."""
    model, flags = "", set()
    try:
        model, flags = _cpuinfo_fields(Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace"))
    except OSError:
        log.debug("no /proc/cpuinfo: ISA flags unknown")
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 0
    return CpuInfo(model=model or platform.processor() or "unknown", flags=frozenset(flags & set(ISA_FLAGS)),
                   cores=cores)
