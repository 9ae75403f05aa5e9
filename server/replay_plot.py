"""A PNG of a ``ReplayReport``: per-class F1 of each bundle (and of the recorded answers) on the
labelled turns, turn latency p50/p95, and each bundle's confusion matrix. matplotlib (the bench
extra) is imported only when a plot is asked for."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ugotme.metrics import PAPER_ORDER
from ugotme.runtime.bundle.manifest import LABELS

from .replay_report import ReplayReport

log = logging.getLogger(__name__)

__all__ = ["write_plot"]


def write_plot(report: ReplayReport, path: Path) -> None:
    """Write the figure to ``path`` (ImportError without matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [f for f in [*report.bundles, report.recorded] if f.f1 is not None]
    n = max(1, len(report.bundles))
    fig = plt.figure(figsize=(max(10, 3.2 * n), 8))
    grid = fig.add_gridspec(2, max(2, n))
    ax = fig.add_subplot(grid[0, : max(2, n) - 1] if n > 1 else grid[0, 0])
    cols = [*PAPER_ORDER, "w-F1"]
    width = 0.8 / max(1, len(rows))
    for k, f in enumerate(rows):
        values = [f.f1.per_class[c] for c in PAPER_ORDER] + [f.f1.weighted_f1]  # type: ignore[union-attr]
        ax.bar(np.arange(len(cols)) + k * width, values, width, label=f"{f.name} (n={f.labelled})")
    ax.set_xticks(np.arange(len(cols)) + width * (len(rows) - 1) / 2, cols, fontsize=8)
    ax.set_ylabel("F1 (%) on labelled turns")
    ax.set_ylim(0, 100)
    if rows:
        ax.legend(fontsize=7)
    else:
        ax.set_title("no labelled turns", fontsize=9)
    lat = fig.add_subplot(grid[0, max(2, n) - 1])
    names = [f.name for f in report.bundles]
    p50 = [f.latency_ms_p50 or 0.0 for f in report.bundles]
    p95 = [f.latency_ms_p95 or 0.0 for f in report.bundles]
    x = np.arange(len(names))
    lat.bar(x - 0.2, p50, 0.4, label="p50")
    lat.bar(x + 0.2, p95, 0.4, label="p95")
    lat.set_xticks(x, names)
    lat.set_ylabel("turn time (ms)")
    lat.legend(fontsize=7)
    for k, f in enumerate(report.bundles):
        cm = fig.add_subplot(grid[1, k])
        cm.imshow(np.asarray(f.confusion), cmap="Blues")
        cm.set_xticks(range(len(LABELS)), [lab[:3] for lab in LABELS], fontsize=7)
        cm.set_yticks(range(len(LABELS)), [lab[:3] for lab in LABELS], fontsize=7)
        cm.set_title(f"{f.name}: label (rows) x answer", fontsize=8)
        for (i, j), v in np.ndenumerate(np.asarray(f.confusion)):
            if v:
                cm.text(j, i, str(v), ha="center", va="center", fontsize=6)
    fig.suptitle(f"replay of {report.sessions_found} sessions: " + ", ".join(f"{f.name} = {f.version}"
                                                                             for f in report.bundles), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    log.info("wrote %s", path)
