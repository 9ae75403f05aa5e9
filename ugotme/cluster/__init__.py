"""Work spread over Ray actors (the ``cluster`` extra): `ugotme replay --ray` and `ugotme eval --ray`.

Importing this package loads nothing of Ray; its modules do, and only the commands given ``--ray``
import them. ``require_ray`` says in one line what to install when Ray is missing.
"""

from __future__ import annotations

import importlib.util

from ugotme.errors import UGotMeError

__all__ = ["ClusterError", "require_ray"]


class ClusterError(UGotMeError, RuntimeError):
    """Ray is missing, or the cluster could not be started or joined."""


def require_ray() -> None:
    """ClusterError when Ray is not installed (``pip install 'ugotme[cluster]'``)."""
    if importlib.util.find_spec("ray") is None:
        raise ClusterError("--ray needs Ray: pip install 'ugotme[cluster]'")
