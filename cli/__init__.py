"""Command-line interface (typer): parses, calls :mod:`morfeo_calib`, prints; no maths."""
