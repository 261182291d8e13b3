"""Shared CLI plumbing: the console, error reporting and exit codes."""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from typing import TypeVar

import typer
from rich.console import Console
from rich.markup import escape

from morfeo_calib.errors import ConfigError, MorfeoError

console = Console(highlight=False)
err_console = Console(stderr=True, highlight=False)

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
            raise typer.Exit(exc.exit_code) from None

    return wrapper  # type: ignore[return-value]


def fail(message: str, code: int) -> None:
    err_console.print(f"[bold red]error:[/] {escape(message)}", soft_wrap=True)
    sys.stderr.flush()
    raise typer.Exit(code)
