"""Runtime subcommands (`ugotme detect`, `ugotme infer`, `ugotme check`), each defined in its own module."""

from __future__ import annotations

import argparse

from . import check_cli, detect_cli, infer_cli


def register(sub: "argparse._SubParsersAction[argparse.ArgumentParser]") -> None:
    detect_cli.register(sub)
    infer_cli.register(sub)
    check_cli.register(sub)
