"""Ref telemetry written by the runner (runner/ref_telemetry.py) fits the LUT: five short
runner observations at different elevations and derotations around one LUT node, the
runner's truth carrying mini's LGS-path NCPA with its flexure, the HO loop preset from a
LUT that lacks the flexure (the "design" model: mini's static terms only), zero-mean random
sodium transients on the LGS path → telemetry files in the layout ``ncpa update`` reads →
``morfeo-calib ncpa update`` → the new LUT's cell moves towards the truth; a lost-loop
observation is rejected and changes nothing.

Runner settings (runner/ref_telemetry.py): noise off, frozen atmosphere with the seeing
scaled from 0.65″ down to 0.002″, i.e. its OPD ~120× smaller (the frozen screen's
residual, which a sped-up Ref loop prints into the offsets in full, otherwise dominates
them: this test is about the NCPA; the TIQSA print is tests/physics/test_runner_ncpa.py's),
the Ref loop sped up ×100 (τ = 0.17 s) for 500 frames (6 τ), samples counted after 300
frames.

What limits the recovery here (measured on one observation at 58°, 28° without
transients, 1000 frames): the Ref loop removes about half of the flexure's science-path
error (15.3 → 7.3 nm RMS over the field: it nulls the error at the three Ref stars with
its ~60 modes, not over the science field), and the update's unweighted least-squares
reading of ``r`` on ``Mc·G`` turns the DM-mode components that the science path hardly sees
into spurious Zernike coefficients (8.4 nm from the truth; 4.5 nm with a science-path
metric). The ≤ 10 % of the issue is shown on the synthetic path
(tests/unit/ncpa/test_ncpa_update.py)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.model import basis_noll, lgs_coefficients
from morfeo_calib.ncpa.preset import make_preset
from morfeo_calib.ncpa.telemetry import Observation, read_telemetry, write_telemetry
from morfeo_calib.runner.ncpa_truth import NCPACondition
from morfeo_calib.runner.ref_telemetry import fast_ref_products, record_observation
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import run

STEPS, SETTLE, SPEEDUP = 500, 300, 100.0
NM = 1e-9
#: (elevation, derotation) per observation: around the LUT node (60°, 120°, 90 km), five
#: observations (``ncpa.update.min_observations``: a robust scale from fewer is unreliable)
CONDITIONS = [(58.0, 121.0), (59.0, 117.0), (60.0, 120.0), (61.0, 123.0), (62.0, 119.0)]
NODE = (3, 8, 2)
TRANSIENT_NM = 3.0  # RMS of the sodium transients, spread over the basis, zero mean
SEEING_ARCSEC = 0.002


def _design(d):
    """The design model: mini's LGS-path terms without their elevation and derotation
    dependence (the flexure the telemetry has to find)."""
    for t in d["ncpa"]["lgs_terms"]:
        for k in ("elevation_cos_nm", "elevation_sin_nm", "derotation_cos_nm", "derotation_sin_nm"):
            t.pop(k, None)
    d["ncpa"]["update"] = {"converged_after_s": SETTLE / 500.0}


@pytest.fixture(scope="module")
def campaign(mini_cfg, ngs_loop_store, ngs_loop_products, tmp_path_factory):
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    root = tmp_path_factory.mktemp("ref_telemetry")
    design_yaml = root / "design.yaml"
    design_yaml.write_text(mutated_yaml(MINI, _design))
    design = load_config(design_yaml)
    store = Store(root / "store")
    shutil.copytree(ngs_loop_store.root, store.root, dirs_exist_ok=True)
    run_plan(design, plan(design, default_graph(), store, ["ncpa_lut"], [{}]), store,
             make_executor(workers=1))  # fmt: skip
    (entry,) = store.entries("ncpa_lut")
    parent = NCPALut.from_product(store.read(entry.key))
    mc = store.read(ngs_loop_products.keys["command_matrix"])  # the 60° node
    fast = fast_ref_products(ngs_loop_products, SPEEDUP)
    atm = mini_cfg.atmosphere.model_copy(update={"seeing_arcsec": SEEING_ARCSEC})
    runner_cfg = mini_cfg.model_copy(update={"atmosphere": atm})
    basis = basis_noll(mini_cfg.ncpa)
    rng = np.random.default_rng(2)
    files, transients = [], []
    for i, (el, rot) in enumerate(CONDITIONS):
        cond = NCPACondition(el, rot, 90000.0 + rng.uniform(-1500.0, 1500.0))
        preset = make_preset(design, parent, el, rot, cond.sodium_altitude_m, command_matrix=mc)
        tr = TRANSIENT_NM * NM * rng.standard_normal(len(basis)) / np.sqrt(len(basis))
        transients.append(tr)
        obs = record_observation(
            runner_cfg, fast, cond, name=f"obs{i}", steps=STEPS, settle_frames=SETTLE,
            preset=preset, sodium_transient=tr, seed=i,
        )  # fmt: skip
        files.append(write_telemetry(root / f"obs{i}.h5", obs))
    return {"yaml": design_yaml, "store": store, "parent": parent, "files": files,
            "transients": np.array(transients), "root": root, "design": design,
            "mc": mc}  # fmt: skip


def _update(c, files):
    """``ncpa update`` of ``files`` from the design LUT (``--lut``: whatever the store's
    newest version after another test's update)."""
    args = [x for f in files for x in ("--telemetry", str(f))]
    store = str(c["store"].root)
    return run("ncpa", "update", "--config", str(c["yaml"]), "--store", store,
               "--lut", c["parent"].key, *args)  # fmt: skip


def _child(c, before):
    new = [e for e in c["store"].entries("ncpa_lut") if e.key not in before]
    assert len(new) == 1
    return NCPALut.from_product(c["store"].read(new[0].key))


def test_runner_telemetry_has_the_update_layout(mini_cfg, ngs_loop_products, tmp_path):
    """A short run (60 frames: 12 Ref cycles): one sample per Ref cycle (100 Hz, every 5
    HO frames), the total offset ``r`` = preset + Ref integrator, read back as written."""
    p = fast_ref_products(ngs_loop_products, SPEEDUP)
    cond = NCPACondition(60.0, 120.0, 90000.0)
    o = record_observation(mini_cfg, p, cond, name="short", steps=60, settle_frames=30)
    back = read_telemetry(write_telemetry(tmp_path / "short.h5", o))
    n_modes = sum(m.shape[1] for m in p.m2c.values())
    assert back.modal_offsets.shape == (12, n_modes)
    assert back.dm_modes == {d.name: p.m2c[d.name].shape[1] for d in mini_cfg.dms}
    np.testing.assert_allclose(back.time_s, (np.arange(12) + 1) * 5 / 500.0)
    assert np.array_equal(back.converged, back.time_s >= 30 / 500.0)
    assert np.array_equal(back.modal_offsets, o.modal_offsets)
    assert np.all(back.modal_offsets[0] == 0.0) and np.any(back.modal_offsets[-1] != 0.0)
    assert np.all(back.elevation_deg == 60.0) and np.all(back.derotation_deg == 120.0)


@pytest.mark.heavy
def test_update_from_runner_telemetry_moves_the_lut_to_the_flexure(campaign, mini_cfg):
    c = campaign
    before = {e.key for e in c["store"].entries("ncpa_lut")}
    r = _update(c, c["files"])
    assert r.returncode == 0, r.stderr
    assert "Mc " in r.stdout and "outlier" not in r.stdout, r.stdout  # read with Mc·G
    child = _child(c, before)
    parent = c["parent"]
    assert child.version == 2 and child.counts[NODE] == 5 and int(np.sum(child.counts)) == 5
    truth = lgs_coefficients(mini_cfg.ncpa, child.basis_noll, *child.axes.nodes()[NODE], 90e3)
    err = np.linalg.norm(child.coefficients[NODE] - truth)
    flex = np.linalg.norm(parent.coefficients[NODE] - truth)
    # measured: the parent is 23.0 nm RMS from the truth (the flexure it lacks), the
    # update 13.1 nm (0.57 of it: the limits of the module docstring; the transients
    # average to ~1.3 nm RMS over five observations)
    assert flex > 20 * NM
    assert err < 0.7 * flex, (err / NM, flex / NM)
    others = np.ones(child.axes.shape, bool)
    others[NODE] = False
    assert np.array_equal(child.coefficients[others], parent.coefficients[others])


@pytest.mark.heavy
def test_a_lost_loop_in_runner_telemetry_is_rejected(campaign):
    """The same observations plus one whose Ref loop never closed (offsets at the preset
    only, from the same track): rejected in its cell, the fit unchanged."""
    c = campaign
    o = read_telemetry(c["files"][2])
    lost = Observation(
        "lost", o.time_s, np.repeat(o.modal_offsets[:1], o.time_s.size, axis=0),
        o.elevation_deg, o.derotation_deg, o.sodium_altitude_m, o.converged, o.dm_modes,
    )  # fmt: skip
    path = write_telemetry(c["root"] / "lost.h5", lost)
    before = {e.key for e in c["store"].entries("ncpa_lut")}
    r = _update(c, c["files"] + [path])
    assert r.returncode == 0, r.stderr
    assert "outlier rejected: lost (lost.h5) in cell (3, 8, 2)" in r.stdout, r.stdout
    dirty = _child(c, before)
    assert dirty.counts[NODE] == 5
    # the clean fit, in process (the update's own code, the same modal images Mc·G)
    from morfeo_calib.ncpa.preset import lgs_modal_images
    from morfeo_calib.ncpa.update import fit_update

    images = lgs_modal_images(c["design"], c["parent"], c["mc"])
    clean = fit_update(
        c["parent"], [read_telemetry(f) for f in c["files"]], c["design"].ncpa.update,
        [images] * len(c["files"]),
    )  # fmt: skip
    np.testing.assert_allclose(dirty.coefficients, clean.lut.coefficients, rtol=0, atol=1e-15)
