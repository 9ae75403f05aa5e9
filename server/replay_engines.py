"""Bundles opened once for many replayed sessions: each session still gets a fresh Engine (its
own ring, worker, context and policy seed), on graph sessions loaded the first time a bundle was
asked for with the same load options (precision, threads, hash check, the roles loaded)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = ["BundleCache"]


class BundleCache:
    """An ``EngineFactory`` (server/replay.py) that keeps each opened bundle for the next session."""

    def __init__(self) -> None:
        self._opened: dict[tuple[str, str, tuple[str, ...]], Any] = {}

    def __call__(self, bundle: Path, options: Any) -> Any:
        from ugotme.runtime.bundle.loader import open_bundle
        from ugotme.runtime.bundle.manifest import ROLE_FACE, Manifest
        from ugotme.runtime.engine import Engine
        from ugotme.runtime.options import faces_fused

        path = Path(bundle).resolve()
        manifest = Manifest.load(path)
        skip = () if faces_fused(options.turn.use_faces, manifest) else (ROLE_FACE,)
        load = options.bundle_options()
        key = (str(path), repr(load), skip)
        opened = self._opened.get(key)
        if opened is None:
            opened = self._opened[key] = open_bundle(path, load, skip_roles=skip)
            log.info("opened %s for replays (%d graph sessions)", path, len(opened.sessions))
        # Engine.close() releases its bundle's session table: give it a copy of the table
        return Engine(dataclasses.replace(opened, sessions=dict(opened.sessions)), options)

    @property
    def opened(self) -> int:
        """How many (bundle, load options) pairs are open."""
        return len(self._opened)

    def close(self) -> None:
        self._opened.clear()
