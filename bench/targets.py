"""The design's latency/memory targets, evaluated on a run's rows (REPORTED, never asserted).

Targets (DESIGN.md section 4): paper-size int8 (masked variant, real text length) turn end ->
command p50 <= 150 ms and p95 <= 250 ms while streaming; p50 <= 60 ms and p95 <= 100 ms when the
last partial transcript matched the final text; reference-exact padding p50 <= 300 ms; >= 20x
faster than the PyTorch baseline end to end; MTCNN cascade >= 1.5x faster than facenet-style
eager; 25 FPS 1280x720 sustained using at most one core; peak RSS <= 1.2 GB (paper-size int8) /
400 MB (default); RSS growth < 20 MB over 10 minutes.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

__all__ = ["evaluate", "format_targets"]

TURN_P50_MS = 150.0
TURN_P95_MS = 250.0
MATCHED_P50_MS = 60.0
MATCHED_P95_MS = 100.0
EXACT_P50_MS = 300.0  # reference-exact padding (256 tokens, 100 face slots), cold
E2E_SPEEDUP = 20.0
MTCNN_SPEEDUP = 1.5
STREAM_FPS = 25.0
STREAM_FPS_SLACK = 0.97  # 24.25 FPS over a window counts as keeping up (timer granularity)
STREAM_MAX_CORES = 1.0
RSS_PAPER_MB = 1200.0
RSS_DEFAULT_MB = 400.0
GROWTH_MB_PER_10_MIN = 20.0


def _target(name: str, bundle: str, value: Optional[float], limit: float, higher_is_better: bool,
            unit: str, note: str = "") -> dict[str, Any]:
    met = None
    if value is not None and not math.isnan(value):
        met = value >= limit if higher_is_better else value <= limit
    return {"target": name, "bundle": bundle, "value": value, "limit": limit,
            "higher_is_better": higher_is_better, "unit": unit, "met": met, "note": note}


def evaluate(rows: Sequence[Any], meta: dict[str, Any]) -> list[dict[str, Any]]:
    """One record per (target, bundle) the run has data for."""
    out: list[dict[str, Any]] = []
    bundles = meta.get("bundles", {})
    for label, info in bundles.items():
        mine = [r for r in rows if r.bundle == label]
        named = {r.name: r for r in mine}
        paper = info.get("name") == "ugotme-paper-size"
        e2e = next((r for r in mine if r.name.startswith("turn end -> command") and "partial" not in r.name), None)
        if e2e is not None and e2e.latency is not None:
            if paper and info.get("variant") == "masked" and info.get("padding") == "dynamic":
                scope = "the target's configuration"
            elif paper:
                scope = "reference-exact padding, reported beside the target"
            else:
                scope = "paper-size target, shown for comparison"
            exact = paper and info.get("padding") == "exact"
            out.append(_target("turn end -> command p50", label, e2e.latency.median,
                               EXACT_P50_MS if exact else TURN_P50_MS, False, "ms", scope))
            out.append(_target("turn end -> command p95", label, e2e.latency.p95, TURN_P95_MS, False, "ms", scope))
            if e2e.ratio is not None:
                out.append(_target("end to end vs PyTorch baseline", label, e2e.ratio, E2E_SPEEDUP, True, "x"))
            matched = next((r for r in mine if r.name.endswith("last partial matched") and r.latency), None)
            if matched is not None:
                out.append(_target("turn end -> command p50, last partial matched", label, matched.latency.median,
                                   MATCHED_P50_MS, False, "ms", scope))
                out.append(_target("turn end -> command p95, last partial matched", label, matched.latency.p95,
                                   MATCHED_P95_MS, False, "ms", scope))
        for size in ("640x480", "1280x720"):
            r = named.get(f"mtcnn {size} ours fp32")
            if r is not None and r.ratio is not None:
                out.append(_target(f"MTCNN {size} vs eager", label, r.ratio, MTCNN_SPEEDUP, True, "x",
                                   "same frame, full resolution, fp32"))
        for phase in ("streaming only", "streaming + turns", "streaming + turns with partials"):
            fps = named.get(f"{phase}: frames decoded per s")
            cpu = named.get(f"{phase}: server CPU")
            if fps is not None:
                out.append(_target(f"sustained 25 FPS 1280x720 ({phase})", label, fps.value,
                                   STREAM_FPS * STREAM_FPS_SLACK, True, "FPS", "frames decoded by the server per s"))
            if cpu is not None:
                out.append(_target(f"server CPU while streaming ({phase})", label, cpu.value, STREAM_MAX_CORES,
                                   False, "cores", "whole server process"))
        rss = named.get("server peak RSS")
        if rss is not None:
            out.append(_target("server peak RSS", label, rss.value, RSS_PAPER_MB if paper else RSS_DEFAULT_MB,
                               False, "MB", "paper-size limit" if paper else "default-bundle limit"))
        growth = next((r for r in mine if r.name.startswith("RSS growth over")), None)
        soak = info.get("stream", {}).get("soak")
        if growth is not None and soak:
            per10 = growth.value * 600.0 / max(soak["seconds"], 1.0)
            out.append(_target("RSS growth per 10 min (extrapolated)", label, per10, GROWTH_MB_PER_10_MIN, False,
                               "MB", f"measured {growth.value:.1f} MB over {soak['seconds'] / 60:.1f} min"))
    return out


def format_targets(targets: Sequence[dict[str, Any]]) -> str:
    lines = ["| target | bundle | value | limit | met |", "|---|---|---:|---:|---|"]
    for t in targets:
        v = t["value"]
        value = "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f} {t['unit']}"
        op = ">=" if t["higher_is_better"] else "<="
        met = {True: "yes", False: "NO", None: "-"}[t["met"]]
        note = f" ({t['note']})" if t["note"] else ""
        lines.append(f"| {t['target']}{note} | {t['bundle']} | {value} | {op} {t['limit']:g} | {met} |")
    return "\n".join(lines)
