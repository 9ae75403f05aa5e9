"""Runtime subcommands (`ugotme detect`, `ugotme infer`, `ugotme check`), each defined in its own module."""

from __future__ import annotations

import argparse

from . import check, detect, infer


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    detect.register(sub)
    infer.register(sub)
    check.register(sub)
