"""Physics of the closed HO loop (runner/loop.py) on the mini products: the controller is
the products' difference equation, an inhibited LGS constellation holds the DM shape, and
a sodium-altitude drift (LGS focus) does not reach the science focus (F_TTF in Mc)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.signal import lfilter

from morfeo_calib.config import derived
from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner.loop import LinearController, load_products, run_loop
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


@pytest.fixture(scope="module")
def products(mini_cfg, tmp_path_factory):
    store = Store(tmp_path_factory.mktemp("loop_store"))
    targets = ["command_matrix", "polc", "modal_bases", "temporal_filters"]
    items = plan(mini_cfg, default_graph(), store, targets, elevation_nodes(mini_cfg))
    run_plan(mini_cfg, items, store, make_executor(workers=2))
    return load_products(mini_cfg, store, 90.0 - mini_cfg.atmosphere.zenith_angle_deg)


def _model(cfg, steps, seed=0):
    return PhysicalModel(cfg, seed=seed, options=RunnerOptions(duration_s=steps / 500.0))


def test_controller_is_the_difference_equation_of_num_den():
    rng = np.random.default_rng(3)
    num, den = np.array([0.4, -0.52, 0.153]), np.array([1.0, -1.995, 0.995])
    ramp = np.linspace(0.0, 1.0, 20)
    e = rng.normal(size=(60, 2))
    ctl = LinearController(num, den, 2, ramp)
    got = np.array([ctl.step(x).copy() for x in e])
    g = np.concatenate([ramp, np.full(40, 1.0)])[:, None]
    want = lfilter(num, den, g * e, axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("law", ["polc", "integrator"])
def test_inhibited_lgs_hold_the_dm_shape(mini_cfg, products, law):
    steps, k_off, k_on = 160, 119, 140
    pm = _model(mini_cfg, steps)
    lgs = [w.name for w in mini_cfg.wfs if w.kind == "lgs"]
    seen = {}

    def on_frame(k, c):
        seen[k] = c.copy()
        if k in (k_off, k_on):
            for n in lgs:
                pm.inhibit(n, k == k_off)

    run_loop(pm, dataclasses.replace(products, law=law), steps, on_frame=on_frame)
    assert np.linalg.norm(seen[k_off] - seen[k_off - 5]) > 1e-3 * np.linalg.norm(seen[k_off])
    for k in range(k_off + 1, k_on + 1):
        np.testing.assert_allclose(seen[k], seen[k_off], rtol=0, atol=1e-12)
    assert np.linalg.norm(seen[steps - 1] - seen[k_on]) > 1e-3 * np.linalg.norm(seen[k_on])


def _on_axis_focus_nm(pm, c):
    """Z4 coefficient [nm RMS] of the DM OPD ``c`` on the science direction nearest axis."""
    i = int(np.argmin(np.hypot(*pm.directions.theta.T)))
    dm = pm.science_opd(0.0, c)[i] - pm.science_opd(0.0, None)[i]
    p = pm.science_pupil
    r2 = p.x**2 + p.y**2
    a = np.linalg.lstsq(np.column_stack([np.ones_like(r2), p.x, p.y, r2]), dm, rcond=None)[0]
    radius = 0.5 * pm.cfg.telescope.diameter_m
    return a[3] * radius**2 / (2 * math.sqrt(3)) / 1e-9


def test_sodium_focus_drift_does_not_reach_the_science_focus(mini_cfg, products):
    steps, drift_m = 300, 500.0
    z = mini_cfg.atmosphere.zenith_angle_deg
    focus = {}
    for drifting in (False, True):
        pm = _model(mini_cfg, steps, seed=2)
        last = {}

        def on_frame(k, c, pm=pm, drifting=drifting, last=last):
            last["c"] = c.copy()
            if drifting:
                pm.set_sodium_altitude_error(drift_m * (k + 1) / steps)

        run_loop(pm, products, steps, ngs_tip_tilt=False, on_frame=on_frame)
        focus[drifting] = _on_axis_focus_nm(pm, last["c"])
    # The LGS focus the drift injects: OPD r²/2 · ΔH/H² over the pupil (range H, ΔH along
    # the line of sight), i.e. Z4 = ΔH R² / (4√3 H²).
    h = derived.lgs_range_m(mini_cfg, z)
    dh = drift_m * derived.airmass(mini_cfg, z)
    r = 0.5 * mini_cfg.telescope.diameter_m
    injected_nm = dh * r**2 / (4 * math.sqrt(3) * h**2) / 1e-9
    assert injected_nm > 100.0
    # ... and it is in the LGS frames the loop reads (noise off: the focus signature alone).
    quiet = PhysicalModel(mini_cfg, options=RunnerOptions(duration_s=0.01, noise=False))
    quiet.set_sodium_altitude_error(drift_m)
    s = quiet.read(np.zeros(quiet.n_slopes), [w.name for w in mini_cfg.wfs if w.kind == "lgs"])
    assert np.sqrt(np.mean(s**2)) > 1e-8
    assert abs(focus[True] - focus[False]) < 0.05 * injected_nm, (focus, injected_nm)
