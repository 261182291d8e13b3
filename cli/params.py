"""Checked command-line parameters: one callback per kind of value, shared by commands.

A value is refused while the command line is parsed, before any work and before the
store is opened: a number that is not finite or outside its range (exit 2), an output
file that is a directory or lies under a file (exit 2), or one the operating system will
not let us write (exit 5). Each refusal is one ``error:`` line naming the option and the
value (:class:`ErrorLineGroup` in :mod:`.common` prints it).

Ranges (units in the option's help): elevations in (0, 90] deg; angles (derotation,
rotations) in [-360, 360] deg; other physical quantities positive and bounded by a
generous physical limit, so that ±1e308 is refused rather than carried into the maths.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import typer

from morfeo_calib.errors import MorfeoError

from .common import (
    MAX_SEED,
    check_number,
    check_writable_dir,
    check_writable_file,
    check_writable_store,
)


def option_name(param) -> str:
    """``--elevation`` for an option, ``FILE`` for an argument."""
    longs = [o for o in getattr(param, "opts", ()) if o.startswith("--")]
    return longs[0] if longs else str(getattr(param, "name", "value")).upper()


def number(
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
    unit: str = "",
) -> Callable:
    """A typer callback refusing (exit 2) a value (or any of a list or pair) that is NaN,
    infinite or outside ``[low, high]`` (open ends as asked); ``None`` passes."""

    def callback(param: typer.CallbackParam, value):
        if value is not None:
            for v in value if isinstance(value, list | tuple) else (value,):
                check_number(
                    option_name(param),
                    v,
                    low,
                    high,
                    low_open=low_open,
                    high_open=high_open,
                    unit=unit,
                )
        return value

    return callback


#: An elevation [deg]: above the horizon, at most the zenith.
ELEVATION = number(0.0, 90.0, low_open=True, unit="°")
#: An angle [deg] (derotation, a rotation): one turn either way.
ANGLE = number(-360.0, 360.0, unit="°")
#: A frame rate [Hz].
RATE_HZ = number(0.0, 1e6, low_open=True, unit=" Hz")
#: A sodium-layer altitude [m] (the layer lies near 90 km).
ALTITUDE_M = number(0.0, 1e6, low_open=True, unit=" m")
#: An R-band magnitude: from Venus (R ≈ −4.5) to far beyond any guide star.
MAGNITUDE = number(-5.0, 40.0)
#: An amplitude [nm].
AMPLITUDE_NM = number(0.0, 1e6, low_open=True, unit=" nm")


def output_file(param: typer.CallbackParam, value: Path | None) -> Path | None:
    """Callback of an option naming a file the command writes."""
    if value is not None:
        check_writable_file(option_name(param), value)
    return value


def output_dir(param: typer.CallbackParam, value: Path | None) -> Path | None:
    """Callback of an option naming a directory the command writes into."""
    if value is not None:
        check_writable_dir(option_name(param), value)
    return value


def figure_file(param: typer.CallbackParam, value: Path | None) -> Path | None:
    """Callback of an option naming a figure: an output file whose extension is a format
    matplotlib writes (``.png``, ``.pdf``, ``.svg``, …)."""
    if value is None:
        return value
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError:
        raise MorfeoError(
            f"{option_name(param)} needs matplotlib: pip install 'morfeo-calib[plot]'"
        ) from None
    formats = sorted(FigureCanvasBase.get_supported_filetypes())
    ext = value.suffix.lower().lstrip(".")
    if ext not in formats:
        raise MorfeoError(
            f"{option_name(param)} {value}: unknown figure format {value.suffix or '(none)'!r}"
            f" (known: {', '.join('.' + f for f in formats)})"
        )
    return output_file(param, value)


def writable_store(param: typer.CallbackParam, value: Path | None) -> Path | None:
    """Callback of ``--store`` for a command that writes products
    (:func:`~.common.check_writable_store`)."""
    if value is not None:
        check_writable_store(option_name(param), value)
    return value


#: A random seed: a non-negative 64-bit integer.
SEED = number(0, MAX_SEED)
#: A count of at least one (frames, repeats, workers, steps), at most ten million.
positive_int = number(1, 10**7)


def printable(param: typer.CallbackParam, value: str | None) -> str | None:
    """Callback of a name option: printable text, no control characters (NUL, newline…)."""
    if value is not None and (not value.strip() or not value.isprintable()):
        raise MorfeoError(
            f"{option_name(param)} {value!r}: give a non-empty name of printable characters"
        )
    return value
