"""The ``morfeo-calib`` application: sub-commands and the process entry point."""

from __future__ import annotations

from pathlib import Path

import typer

from morfeo_calib import __version__
from morfeo_calib.config import load_config
from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products.store import Store

from . import (
    build_cmd,
    config_cmd,
    control_cmd,
    misreg_cmd,
    ncpa_cmd,
    pupil_cmd,
    schedule_cmd,
    store_cmd,
    validate_cmd,
)
from .common import ErrorLineGroup, console, handles_errors

EXIT_CODES = (
    "Exit codes: 0 ok; 1 a validation ran and failed; 2 usage or configuration error; "
    "3 product integrity error; 4 a stage failed; 5 the operating system refused "
    "(disk full, read-only or unwritable store)."
)

app = typer.Typer(
    cls=ErrorLineGroup,
    name="morfeo-calib",
    help="Regenerate, version and validate the MORFEO control matrices.",
    epilog=EXIT_CODES,
    rich_markup_mode=None,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)
app.add_typer(config_cmd.app, name="config")
app.add_typer(control_cmd.app, name="control")
app.add_typer(store_cmd.app, name="store")
app.add_typer(misreg_cmd.app, name="misreg")
app.add_typer(ncpa_cmd.app, name="ncpa")
app.add_typer(pupil_cmd.app, name="pupil")
schedule_cmd.register(app)
build_cmd.register(app)
validate_cmd.register(app)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"morfeo-calib {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
) -> None:
    """Regenerate, version and validate the MORFEO control matrices."""


@app.command("run")
@handles_errors
def run(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
    scheduler: str = typer.Option(
        None, "--scheduler", help="Address of an existing dask.distributed scheduler."
    ),
) -> None:
    """The main job: validate the configuration, build every product, verify the store,
    and end with the closed-loop validation gate (exit 1 when it fails)."""
    cfg = load_config(config)
    console.print(f"[green]ok[/] configuration '{cfg.name}' is valid")
    build_cmd.execute(config, store, None, None, None, scheduler)
    problems = Store(store).verify_isolated()
    if problems:
        raise ProductIntegrityError("\n".join(p.format() for p in problems))
    console.print(f"[green]ok[/] every product in {store} verified")
    validate_cmd.execute(config, store, report_path=store / "validation" / "report.json")


def main() -> None:
    """Console-script entry point. ``SIGXFSZ`` is ignored: a write past the file-size
    limit raises ``OSError(EFBIG)`` (exit 5) instead of killing the process."""
    from morfeo_calib.products.file_limits import ignore_sigxfsz

    ignore_sigxfsz()
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
