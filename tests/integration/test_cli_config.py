"""The installed ``morfeo-calib`` command: exit codes and messages, never a traceback."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import MINI, MORFEO

EXE = shutil.which("morfeo-calib") or str(Path(sys.executable).parent / "morfeo-calib")


#: A guard against a hung command, not a performance threshold: far above what any CLI
#: call here takes on a loaded 2-core machine (the full `run` takes ~2 min there).
HANG_GUARD_S = 1800


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=HANG_GUARD_S)


def test_validate_morfeo_ok():
    r = run("config", "validate", str(MORFEO))
    assert r.returncode == 0, r.stderr
    assert "valid" in r.stdout


@pytest.mark.parametrize(
    "edit, field",
    [
        (lambda t: t.replace("radius_arcsec: 45.0", "radius_arcsec: -45.0"), "lgs.radius_arcsec"),
        (
            lambda t: t.replace("  pupil_samples: 480\n", "  pupil_samples: 480\n  colour: red\n"),
            "telescope.colour",
        ),
    ],
    ids=["negative-lgs-radius", "unknown-key"],
)
def test_validate_bad_morfeo_exits_2_naming_the_field(tmp_path, edit, field):
    text = MORFEO.read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(edit(text))
    assert bad.read_text() != text
    r = run("config", "validate", str(bad))
    assert r.returncode == 2
    assert field in r.stderr
    assert "Traceback" not in r.stderr + r.stdout


@pytest.mark.parametrize(
    "content, words",
    [(None, "file not found"), ("name: [oops\n", "malformed YAML"), ("- 1\n", "mapping")],
)
def test_unreadable_inputs_exit_2(tmp_path, content, words):
    p = tmp_path / "c.yaml"
    if content is not None:
        p.write_text(content)
    r = run("config", "validate", str(p))
    assert r.returncode == 2 and words in r.stderr
    assert "Traceback" not in r.stderr


def test_usage_error_exits_2():
    r = run("config", "validate")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr


def test_show_json_has_derived_geometry():
    r = run("config", "show", str(MINI), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["config"]["name"] == "mini"
    assert doc["derived"]["lgs_range_m"] == pytest.approx(90e3 / 0.8660254037844386)
    assert doc["derived"]["wfs"]["LGSWFS1"]["valid_subapertures"] > 0


def test_show_tables():
    r = run("config", "show", str(MINI), "--zenith", "45")
    assert r.returncode == 0, r.stderr
    assert "LGSWFS1" in r.stdout and "M4" in r.stdout and "airmass 1.4142" in r.stdout


def test_schema_command_writes_files(tmp_path):
    r = run("config", "schema", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    schema = json.loads((tmp_path / "config.schema.json").read_text())
    assert "telescope" in schema["properties"]


def test_version():
    r = run("--version")
    assert r.returncode == 0 and "morfeo-calib" in r.stdout


def test_lo_at_1_khz_passes_config_validate(tmp_path):
    """Issue 30 (was refused since issue 15, when the runner could not run it): the seed's
    1 kHz LO (1 ms frames, d = 3) beside the 500 Hz HO loop is a valid configuration."""
    from tests.conftest import mutated_yaml
    from tests.unit.config.test_validators import _lo_at_1khz

    cfg = tmp_path / "lo1k.yaml"
    cfg.write_text(mutated_yaml(MINI, _lo_at_1khz))
    r = run("config", "validate", str(cfg))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
