"""``morfeo-calib misreg estimate`` on measured files: results, refusals, invalid estimates.

The measured matrices come from the runner's independent model (noise-free push-pull of
M4's automatic probe modes seen by LGSWFS1 and LGSWFS4) with a known true M4 placement,
written as HDF5 or FITS the way a telescope calibration would hand them over.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.config.models import DMMisregistration
from morfeo_calib.misregistration.measured_io import write_measured, write_measured_fits
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.products.store import Store
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import run

PITCH = 0.8  # M4 pitch = mini subaperture [m]
TRUE = DMMisregistration(shift_x_m=0.3 * PITCH, shift_y_m=-0.11 * PITCH, rotation_deg=0.7)


def _measure(true: DMMisregistration, wfs=("LGSWFS1", "LGSWFS4")):
    from morfeo_calib.misregistration.campaign import measure_from_runner

    cfg = load_config(MINI)
    val = cfg.validation.model_copy(update={"true_dm_misregistration": {"M4": true}})
    cfg = cfg.model_copy(update={"validation": val})
    return measure_from_runner(
        cfg, 30.0, seed=0, noise=False, repeats=1, amplitude_m=500e-9,
        wfs_names=list(wfs), dm_names=["M4"],
    )  # fmt: skip


@pytest.fixture(scope="module")
def measured():
    return _measure(TRUE)


def _estimate(path, store):
    return run(
        "misreg", "estimate", "--config", str(MINI), "--store", str(store), "--measured", str(path)
    )


def _only_estimate(store):
    entries = Store(store).entries("misregistration")
    assert len(entries) == 1
    return Store(store).read(entries[0].key)


@pytest.mark.parametrize("fmt", ["h5", "fits"])
def test_estimate_from_a_measured_file(measured, tmp_path, fmt):
    path = tmp_path / f"measured.{fmt}"
    (write_measured if fmt == "h5" else write_measured_fits)(path, measured)
    store = tmp_path / "store"
    r = _estimate(path, store)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "valid estimate" in r.stdout
    p = _only_estimate(store)
    m4 = p.metadata["dms"]["M4"]
    # the runner's sampling differs from the closed-form model: ~1e-4 subap, ~0.02°
    assert m4["shift_x_m"] == pytest.approx(TRUE.shift_x_m, abs=2e-3 * PITCH)
    assert m4["shift_y_m"] == pytest.approx(TRUE.shift_y_m, abs=2e-3 * PITCH)
    assert math.degrees(m4["rotation_rad"]) == pytest.approx(TRUE.rotation_deg, abs=0.05)
    assert p.metadata["valid"] and set(p.metadata["pairs"]) == {"LGSWFS1/M4", "LGSWFS4/M4"}
    hist = p.datasets["pairs/LGSWFS1/M4/history"].data
    assert 1 <= hist.shape[0] <= 10


def _altered(measured, fn):
    m = measured[0]
    return [MeasuredInteraction(m.wfs, m.dm, m.probe_modes, fn(m.matrix.copy()), 30.0)]


def _nan(a):
    a[3, 2] = np.nan
    return a


@pytest.mark.parametrize(
    "alter, words",
    [
        (lambda a: np.zeros_like(a), "all zeros"),
        (_nan, "non-finite"),
        (lambda a: a[:-2], "expected"),
        (lambda a: np.random.default_rng(1).standard_normal(a.shape) * a.std(), "correlation"),
    ],
    ids=["zeros", "nan", "shape", "pure-noise"],
)
def test_bad_measurements_are_refused_and_write_nothing(measured, tmp_path, alter, words):
    path = tmp_path / "bad.h5"
    write_measured(path, _altered(measured, alter))
    store = tmp_path / "store"
    r = _estimate(path, store)
    assert r.returncode == 2, r.stdout + r.stderr
    assert words in r.stderr and "LGSWFS1/M4" in r.stderr
    assert "Traceback" not in r.stderr
    assert not store.exists()


def test_estimate_outside_the_capture_range_is_invalid(tmp_path):
    far = _measure(DMMisregistration(shift_x_m=1.0), wfs=("LGSWFS1",))  # 1.25 pitch
    path = tmp_path / "far.h5"
    write_measured(path, far)
    store = tmp_path / "store"
    config = tmp_path / "capture.yaml"  # this site accepts at most 1 pitch from the model
    config.write_text(
        mutated_yaml(MINI, lambda d: d.update(misregistration={"capture_range_pitch": 1.0}))
    )
    r = run(
        "misreg", "estimate", "--config", str(config), "--store", str(store),
        "--measured", str(path),
    )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert "capture range" in r.stderr
    p = _only_estimate(store)  # kept for the record, marked invalid
    assert p.metadata["valid"] is False
    r = run("build", "modal_bases", "--config", str(MINI), "--store", str(store), "--dry-run")
    # build applies none, and says why
    assert r.returncode == 0 and "(applied)" not in r.stdout, r.stdout
    assert "no estimate applied" in r.stdout and "capture range" in r.stdout


def test_missing_file_and_both_sources_are_usage_errors(tmp_path):
    r = _estimate(tmp_path / "nope.h5", tmp_path / "s")
    assert r.returncode == 2 and "no such file" in r.stderr
    r = run(
        "misreg", "estimate", "--config", str(MINI), "--store", str(tmp_path / "s"),
        "--measured", str(tmp_path / "nope.h5"), "--from-runner",
    )  # fmt: skip
    assert r.returncode == 2 and "exactly one" in r.stderr


def test_one_pair_without_a_noise_statement_is_stored_unverified(measured, tmp_path):
    """Issue 30: LGSWFS1/M4 alone, no noise_rms: valid (exit 0) but nothing cross-checks
    it — the product says why, and build does not apply it unless accepted."""
    from morfeo_calib.misregistration.apply import effective_config

    path = tmp_path / "one.h5"
    write_measured(path, _altered(measured, lambda a: a))
    store = tmp_path / "store"
    r = _estimate(path, store)
    assert r.returncode == 0, r.stdout + r.stderr
    out = " ".join(r.stdout.split())
    assert "unverified M4" in out and "--accept-unverified" in out
    why = _only_estimate(store).metadata["dms"]["M4"]["unverified"]
    assert "seen by 1 measurement pair" in why and "no noise statement" in why
    cfg, notes = effective_config(load_config(MINI), Store(store))
    assert cfg == load_config(MINI) and "unverified" in notes[0].describe()
