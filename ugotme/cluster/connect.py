"""Starting or joining a Ray runtime for the length of one command.

``address="auto"`` starts a local runtime on this machine (its cores; no dashboard), shut down at
the end; any other address joins that cluster (``ray start --head`` printed it; "ray://HOST:10001"
for a Ray client), left running. A runtime this process already started (tests) is reused as is.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Optional

import ray

from . import ClusterError

log = logging.getLogger(__name__)

__all__ = ["Cluster", "connect", "LOCAL"]

LOCAL = "auto"


@dataclass(frozen=True)
class Cluster:
    """The runtime a command runs on: how it was reached, its CPUs, and what reaching it cost."""

    address: str  # "auto" or the address joined
    started: bool  # this command started it (and will shut it down)
    cpus: int
    startup_s: float  # ray.init's wall time (0 when one was already running in this process)


@contextmanager
def connect(address: str, num_cpus: Optional[int] = None) -> Iterator[Cluster]:
    """A Ray runtime at ``address`` (the module docstring) for the ``with`` body."""
    if ray.is_initialized():
        yield Cluster(address, False, int(ray.cluster_resources().get("CPU", 1)), 0.0)
        return
    t0 = time.perf_counter()
    try:
        if address == LOCAL:
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                     logging_level=logging.WARNING)
        else:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
        raise ClusterError(f"--ray {address}: cannot {'start' if address == LOCAL else 'join'} a Ray runtime: "
                           f"{exc}") from exc
    startup = time.perf_counter() - t0
    cluster = Cluster(address, True, int(ray.cluster_resources().get("CPU", 1)), startup)
    log.info("Ray runtime %s: %d CPUs, ready in %.1f s", "started" if address == LOCAL else f"at {address}",
             cluster.cpus, startup)
    try:
        yield cluster
    finally:
        ray.shutdown()
