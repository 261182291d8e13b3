"""Command-line interface (typer): parses, calls :mod:`morfeo_calib`, prints; no maths."""

from __future__ import annotations

import sys


def main() -> None:
    """Console-script entry point: ``--version`` answers before the (heavy) sub-commands
    and their numerical dependencies are imported."""
    if sys.argv[1:] == ["--version"]:
        from morfeo_calib import __version__

        print(f"morfeo-calib {__version__}")
        return
    from morfeo_calib.cli.app import main as app_main

    app_main()
