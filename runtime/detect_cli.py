"""`ugotme detect` (owned by the runtime-vision engineer; placeholder until then)."""

from __future__ import annotations

import argparse


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add the `detect` subcommand (not yet implemented)."""
