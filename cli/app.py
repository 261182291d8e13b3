"""The ``morfeo-calib`` application: sub-commands and the process entry point."""

from __future__ import annotations

from pathlib import Path

import typer

from . import config_cmd, control_cmd
from .common import console, handles_errors
from morfeo_calib import __version__
from morfeo_calib.config import derived, load_config

app = typer.Typer(
    name="morfeo-calib",
    help="Regenerate, version and validate the MORFEO control matrices.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.add_typer(config_cmd.app, name="config")
app.add_typer(control_cmd.app, name="control")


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
    """Exit codes: 0 ok, 1 validation failed, 2 usage or configuration error,
    3 product integrity error."""


@app.command("run")
@handles_errors
def run(
    config: Path = typer.Option(..., "--config", "-c", help="YAML configuration file."),
    store: Path = typer.Option(Path("store"), "--store", help="Product store directory."),
) -> None:
    """The main job: validate the configuration and report its derived geometry."""
    cfg = load_config(config)
    geo = derived.summary(cfg)
    n_lgs = sum(g["slopes"] for g in geo["wfs"].values() if g["kind"] == "lgs")
    console.print(
        f"[green]ok[/] configuration '{cfg.name}' is valid: {len(cfg.wfs)} WFS "
        f"({n_lgs} LGS slopes), {len(cfg.dms)} DMs, {len(cfg.reconstruction)} layers; "
        f"store {store}"
    )


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
