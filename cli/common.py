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
from typer.core import TyperGroup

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


def _existing_ancestor(path: Path) -> Path:
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable(option: str, path: Path, base: Path) -> None:
    """Refuse (exit 5) ``path`` when the OS will not create a file in the directory
    ``base`` (its nearest existing ancestor) ; nothing is left behind."""
    try:
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as exc:
        raise StoreIOError(f"{option} {path}: cannot write there ({exc.strerror or exc})") from None


def check_writable_file(option: str, path: Path) -> None:
    """Refuse, before any work and without creating anything, an output file that cannot
    be written: a directory or a path under a file (exit 2), a place the operating
    system will not write into (exit 5)."""
    if path.is_dir():
        raise MorfeoError(f"{option} {path} is a directory; give a file name")
    base = _existing_ancestor(path.parent)
    if not base.is_dir():
        raise MorfeoError(f"{option} {path}: {base} is not a directory")
    check_writable(option, path, base)


def check_writable_dir(option: str, path: Path) -> None:
    """Refuse an output directory that is a file or lies under one (exit 2), or that the
    operating system will not write into (exit 5); nothing is created."""
    base = _existing_ancestor(path)
    if not base.is_dir():
        raise MorfeoError(f"{option} {path}: {base} is not a directory")
    check_writable(option, path, base)


def check_writable_store(option: str, path: Path) -> None:
    """Refuse, before any work, a store a command is to write into: a file (exit 2),
    one the operating system will not write into (exit 5). A missing store passes (the
    command creates it, or refuses it when it must hold products)."""
    if path.exists() and not path.is_dir():
        raise MorfeoError(f"{path}: not a directory, cannot be a product store")
    if path.is_dir():
        check_writable(option, path, path)
    else:
        check_writable_dir(option, path)


#: click's exception classes as typer vendors them (reached through its public
#: ``BadParameter``): a usage error, and the base of every click error.
_CLICK = {c.__name__: c for c in typer.BadParameter.__mro__}
_UsageError, _ClickException = _CLICK["UsageError"], _CLICK["ClickException"]


def _show_click_error(exc) -> int:
    """Print a click error as one ``error:`` line (after the usage hint of a usage error);
    help screens (``no_args_is_help``) are shown as click shows them."""
    if type(exc).show not in (_UsageError.show, _ClickException.show):
        exc.show()
        return exc.exit_code
    ctx = getattr(exc, "ctx", None)
    if ctx is not None:
        hint = ""
        if ctx.command.get_help_option(ctx) is not None:
            hint = f"Try '{ctx.command_path} {ctx.help_option_names[0]}' for help."
        err_console.print(ctx.get_usage(), markup=False, highlight=False, soft_wrap=True)
        if hint:
            err_console.print(hint, markup=False, highlight=False, soft_wrap=True)
    err_console.print(f"[bold red]error:[/] {escape(exc.format_message())}", soft_wrap=True)
    return exc.exit_code


class ErrorLineGroup(TyperGroup):
    """The application's root group: every failure, including those met while the
    command line is parsed (a bad option value, a parameter callback's refusal), ends in
    one ``error:`` line and an exit code of README's table (click would print
    ``Error:`` after the usage, and a :class:`MorfeoError` from a callback would be a
    traceback)."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **kw):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **kw)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **kw)
            code = rv if isinstance(rv, int) else 0
        except _ClickException as exc:
            code = _show_click_error(exc)
        except MorfeoError as exc:
            report_error(exc)
            code = exc.exit_code
        except OSError as exc:
            err_console.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)
            code = EXIT_OS
        except typer.Abort:
            err_console.print("[bold red]error:[/] aborted", soft_wrap=True)
            code = 1
        sys.stdout.flush()
        sys.stderr.flush()
        sys.exit(code)


def fail(message: str, code: int) -> None:
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    sys.stderr.flush()
    raise typer.Exit(code)
