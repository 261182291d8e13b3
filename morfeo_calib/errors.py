"""Exceptions shared across the package, and the CLI exit codes they map to.

Exit codes (documented in README.md and docs/cli.md):

* ``0`` — success;
* ``1`` — a validation ran and failed (closed-loop gate, invalid estimate); ``store
  diff``: the products differ;
* ``2`` — usage or configuration error (bad YAML, unknown key, unphysical value);
* ``3`` — product integrity error (checksum mismatch, unknown product type, newer schema);
* ``4`` — a stage failed while computing (a numerical failure or a bug: nothing written);
* ``5`` — the operating system refused an operation (disk full, read-only or unwritable
  store, permission denied).
"""

from __future__ import annotations

from dataclasses import dataclass

EXIT_OK = 0
EXIT_VALIDATION_FAILED = 1
EXIT_USAGE = 2
EXIT_INTEGRITY = 3
EXIT_STAGE_FAILED = 4
EXIT_OS = 5


class MorfeoError(Exception):
    """Base class of the errors a user can cause; the CLI prints them without traceback."""

    exit_code = EXIT_USAGE


def format_loc(loc: tuple) -> str:
    """Format a location tuple as a YAML path: ``("wfs", 2, "n_subap")`` → ``wfs[2].n_subap``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


@dataclass(frozen=True)
class ConfigProblem:
    """One problem found in a configuration.

    ``loc`` is the location in the YAML document (``("wfs", 2, "n_subap")``), ``value``
    the offending value as written (``has_value`` is false when the key is missing) and
    ``line`` the 1-based line in the file when known.
    """

    loc: tuple
    message: str
    value: object = None
    has_value: bool = True
    line: int | None = None

    @property
    def path(self) -> str:
        return format_loc(self.loc)

    def format(self, source: str | None = None) -> str:
        where = ""
        if source is not None:
            where = f"{source}:{self.line}: " if self.line else f"{source}: "
        val = f" (got {self.value!r})" if self.has_value else ""
        return f"{where}{self.path or '<root>'}: {self.message}{val}"


class ConfigError(MorfeoError):
    """A configuration could not be loaded or validated; carries every problem found."""

    exit_code = EXIT_USAGE

    def __init__(self, problems: list[ConfigProblem], source: str | None = None):
        self.problems = list(problems)
        self.source = source
        super().__init__("\n".join(p.format(source) for p in self.problems))


class ProductIntegrityError(MorfeoError):
    """A product on disk is corrupt, of unknown type, or of a newer schema version."""

    exit_code = EXIT_INTEGRITY


class ProductNotFoundError(MorfeoError):
    """No product in the catalog matches the requested type and conditions."""

    exit_code = EXIT_USAGE


class StoreIOError(MorfeoError):
    """The operating system refused a write (disk full, read-only store, permission).

    ``hdf5_poisoned``: HDF5 itself met the error while writing and may hold the file
    in a state it cannot close; the CLI then exits without running HDF5's shutdown.
    """

    exit_code = EXIT_OS

    def __init__(self, message: str, hdf5_poisoned: bool = False):
        super().__init__(message)
        self.hdf5_poisoned = hdf5_poisoned


class ValidationFailed(MorfeoError):
    """A validation ran to completion and found the products wanting."""

    exit_code = EXIT_VALIDATION_FAILED
