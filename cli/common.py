"""Shared CLI plumbing: the console, error reporting and exit codes."""

from __future__ import annotations

import math
import os
import sys
import tempfile
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from morfeo_calib.errors import EXIT_OS, ConfigError, MorfeoError, StoreIOError

#: Width of the output when it is not a terminal (CI logs, pipes): wide enough that no
#: table cell is cut or folded (rich would otherwise assume 80 columns).
LOG_WIDTH = 1000


def _width(stream) -> int | None:
    if "COLUMNS" in os.environ:
        return None  # rich honours it
    try:
        return None if stream.isatty() else LOG_WIDTH
    except (AttributeError, ValueError):
        return LOG_WIDTH


console = Console(highlight=False, width=_width(sys.stdout))
err_console = Console(stderr=True, highlight=False, width=_width(sys.stderr))

F = TypeVar("F", bound=Callable)


def report_error(exc: MorfeoError) -> None:
    """Print a user error, one line per problem, no traceback."""
    if isinstance(exc, ConfigError):
        n = len(exc.problems)
        err_console.print(
            f"[bold red]error:[/] configuration invalid ({n} problem{'s' * (n != 1)})"
        )
        for p in exc.problems:
            err_console.print("  " + p.format(exc.source), markup=False, soft_wrap=True)
    else:
        err_console.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)


def handles_errors(fn: F) -> F:
    """Turn :class:`MorfeoError` into its message and exit code."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except MorfeoError as exc:
            report_error(exc)
            if getattr(exc, "hdf5_poisoned", False):
                # HDF5 met the I/O error itself and may segfault closing its files at
                # exit; the product was not written (its temporary is removed), so leave.
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(exc.exit_code)
            raise typer.Exit(exc.exit_code) from None
        except OSError as exc:  # the operating system refused: not a validation failure
            err_console.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)
            raise typer.Exit(EXIT_OS) from None

    return wrapper  # type: ignore[return-value]


#: Largest seed accepted (numpy's generators take any non-negative integer; 2⁶³ − 1
#: keeps it a signed 64-bit number in reports).
MAX_SEED = 2**63 - 1


def check_number(
    option: str,
    value: float | None,
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
    unit: str = "",
) -> None:
    """Refuse (MorfeoError, exit 2) a numeric option that is NaN, infinite or outside
    ``[low, high]`` (``(`` / ``)`` when open); ``None`` (not given) passes."""
    if value is None:
        return
    inside = math.isfinite(value) and (
        (low < value if low_open else low <= value)
        and (value < high if high_open else value <= high)
    )
    if not inside:
        lo, hi = "(" if low_open else "[", ")" if high_open else "]"
        raise MorfeoError(
            f"{option} {value:g}{unit} is outside {lo}{low:g}{unit}, {high:g}{unit}{hi}"
        )


def check_writable_file(option: str, path: Path) -> None:
    """Refuse, before any work, an output file that cannot be written: a directory
    (exit 2), or a directory the operating system will not write into (exit 5)."""
    if path.is_dir():
        raise MorfeoError(f"{option} {path} is a directory; give a file name")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as exc:
        raise StoreIOError(f"{option} {path}: cannot write there ({exc})") from None


def fail(message: str, code: int) -> None:
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    sys.stderr.flush()
    raise typer.Exit(code)
