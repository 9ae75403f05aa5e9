"""`ugotme infer` (owned by the runtime-engine engineer; placeholder until then)."""

from __future__ import annotations

import argparse


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    """Add the `infer` subcommand (not yet implemented)."""
