"""Benchmark rows, the printed table, the JSON report and the latency plot."""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from .machine import load_average, machine_line
from .stats import Latency, summarise

log = logging.getLogger(__name__)

__all__ = ["Row", "latency_row", "value_row", "set_ratio", "format_table", "write_json", "write_plot",
           "REPORT_VERSION"]

REPORT_VERSION = 1
MAX_SAMPLES_IN_JSON = 500


@dataclass
class Row:
    """One line of the table.

    Latency rows carry ``latency`` (ms) and their ``samples``; value rows (rates, CPU shares,
    memory) carry ``value`` in ``unit``. ``ratio`` is ``ratio_of`` row's median divided by this
    row's median (> 1: this row is faster), e.g. torch-eager / ours.
    """

    name: str
    group: str  # "stage" | "e2e" | "baseline" | "stream" | "memory"
    bundle: str = ""
    unit: str = "ms"
    latency: Optional[Latency] = None
    samples: list[float] = field(default_factory=list)
    value: Optional[float] = None
    ratio: Optional[float] = None
    ratio_of: str = ""
    notes: str = ""
    load_1min: float = float("nan")  # load average when the row was measured
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def median(self) -> float:
        if self.latency is not None:
            return self.latency.median
        return self.value if self.value is not None else float("nan")

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "group": self.group, "bundle": self.bundle,
                               "unit": self.unit}
        if self.latency is not None:
            out.update(self.latency.as_dict())
            out["samples_ms"] = [round(s, 4) for s in self.samples[:MAX_SAMPLES_IN_JSON]]
        if self.value is not None:
            out["value"] = self.value
        out["ratio"] = self.ratio
        out["ratio_of"] = self.ratio_of
        out["notes"] = self.notes
        out["load_1min"] = self.load_1min
        if self.extra:
            out["extra"] = self.extra
        return out


def latency_row(name: str, group: str, samples: Sequence[float], bundle: str = "", notes: str = "",
                **extra: Any) -> Row:
    return Row(name=name, group=group, bundle=bundle, latency=summarise(samples), samples=list(samples),
               notes=notes, load_1min=load_average()[0], extra=dict(extra))


def value_row(name: str, group: str, value: float, unit: str, bundle: str = "", notes: str = "",
              **extra: Any) -> Row:
    return Row(name=name, group=group, bundle=bundle, unit=unit, value=float(value), notes=notes,
               load_1min=load_average()[0], extra=dict(extra))


def set_ratio(row: Row, reference: Optional[Row]) -> None:
    """row.ratio = reference median / row median (the speed-up of ``row`` over ``reference``)."""
    if reference is None or reference.latency is None or row.latency is None or row.latency.median <= 0:
        return
    row.ratio = reference.latency.median / row.latency.median
    row.ratio_of = reference.name


def _fmt(v: Optional[float], digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if abs(v) >= 1000:
        return f"{v:,.0f}"
    if abs(v) >= 100:
        return f"{v:.1f}"
    if abs(v) >= 0.1:
        return f"{v:.{digits}f}"
    return f"{v:.4f}"


def format_table(rows: Sequence[Row], machine: Optional[dict[str, Any]] = None) -> str:
    """A Markdown table: one line per row, grouped in the order given; ``machine`` (machine_info):
    a first line saying which CPU the figures belong to."""
    head = (f"{machine_line(machine)}\n\n" if machine else "") + (
        "| bundle | row | median | p95 | p99 | min | max | runs | unit | ratio | load | notes |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---|")
    lines = [head]
    for r in rows:
        if r.latency is not None:
            lat = r.latency
            cells = [_fmt(lat.median), _fmt(lat.p95), _fmt(lat.p99), _fmt(lat.min), _fmt(lat.max),
                     str(lat.runs)]
        else:
            cells = [_fmt(r.value), "", "", "", "", ""]
        ratio = f"{r.ratio:.2f}x" if r.ratio is not None else ""
        lines.append(f"| {r.bundle} | {r.name} | " + " | ".join(cells) +
                     f" | {r.unit} | {ratio} | {_fmt(r.load_1min, 1)} | {r.notes} |")
    return "\n".join(lines)


def _strict(obj: Any) -> Any:
    """NaN/inf -> None and tuples -> lists, so the file is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def write_json(path: Path, rows: Sequence[Row], meta: dict[str, Any]) -> None:
    data = _strict({"report_version": REPORT_VERSION, **meta, "rows": [r.as_dict() for r in rows]})
    Path(path).write_text(json.dumps(data, indent=1, allow_nan=False, default=str) + "\n", encoding="utf-8")
    log.info("wrote %s (%d rows)", path, len(rows))


def write_plot(path: Path, rows: Sequence[Row], title: str = "ugotme latency distributions") -> None:
    """Box plots of every latency row's samples (log-scale ms), one panel per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[Row]] = {}
    for r in rows:
        if r.latency is not None and r.samples:
            groups.setdefault(r.group, []).append(r)
    if not groups:
        log.warning("no latency rows to plot")
        return
    heights = [max(1.5, 0.28 * len(g) + 0.9) for g in groups.values()]
    fig, axes = plt.subplots(len(groups), 1, figsize=(11, sum(heights)),
                             gridspec_kw={"height_ratios": heights}, squeeze=False)
    for ax, (group, grows) in zip(axes[:, 0], groups.items()):
        labels = [f"{r.bundle}: {r.name}" if r.bundle else r.name for r in grows]
        ax.boxplot([r.samples for r in grows], orientation="horizontal", whis=(1, 99), showfliers=True,
                   flierprops={"markersize": 2})
        ax.set_yticks(range(1, len(grows) + 1), labels, fontsize=7)
        ax.set_xscale("log")
        ax.invert_yaxis()
        ax.set_title(group, fontsize=9, loc="left")
        ax.grid(axis="x", alpha=0.3, which="both")
    axes[-1, 0].set_xlabel("ms (log scale); boxes: quartiles, whiskers: p1..p99")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    log.info("wrote %s", path)
