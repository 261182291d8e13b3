"""The gate judges every stored degraded command matrix (issue 29): mutated degraded
products, written under their own keys with valid checksums, are rejected by a named
``degraded_<pattern>_*`` check; the correct products pass every one.

The degraded pass (:func:`~morfeo_calib.runner.degraded_loop.degraded_pass`) runs on one
runner model shared by the tests (the closed loop is run by the slow test through
:func:`~morfeo_calib.runner.gate.validate`).
"""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.products.product import Dataset
from morfeo_calib.products.store import Store
from morfeo_calib.runner.degraded_checks import stored_patterns
from morfeo_calib.runner.degraded_loop import degraded_pass
from morfeo_calib.runner.gate import GateThresholds, runner_options, validate
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

ELEV = 60.0
P1 = (False, True, True, True, True, True)  # LGSWFS1 lost
P2 = (True, False, True, True, True, True)  # LGSWFS2 lost
P14 = (False, True, True, False, True, True)  # LGSWFS1 and LGSWFS4 lost


@pytest.fixture(scope="module")
def base(mini_cfg, full_build):
    """The full mini build (degraded matrices at the configuration's 60° node), the
    gate's nominal products, one runner model and the stored patterns."""
    store = full_build[0]
    nominal = load_products(mini_cfg, store, ELEV)
    opt = runner_options(mini_cfg, RunnerOptions(duration_s=0.05))
    pm = PhysicalModel(mini_cfg, zenith_angle_deg=zenith_from_elevation(ELEV), seed=0,
                       options=opt)  # fmt: skip
    found = dict(stored_patterns(mini_cfg, store, ELEV))
    return store, nominal, pm, found


def _pass(cfg, store, nominal, pm, patterns, found):
    checks, figures = degraded_pass(
        cfg, store, ELEV, pm, nominal, [(p, found[p]) for p in patterns], seed=0,
        th=GateThresholds.from_config(cfg), steps=40, selection="none", lgs_disturbances=False,
    )  # fmt: skip
    return {c.name: c for c in checks}, figures


def _label(p) -> str:
    return "".join("1" if v else "0" for v in p)


def _mutated(src: Store, tmp_path, writes: dict) -> Store:
    """A copy of ``src`` in which each product ``key`` of ``writes`` has its datasets
    replaced by ``writes[key]`` (name → array), written under its own key (checksums
    recomputed by the store)."""
    dst = Store(shutil.copytree(src.root, tmp_path / "mutated"))
    for key, data in writes.items():
        p = dst.read(key)
        ds = dict(p.datasets)
        for name, arr in data.items():
            old = ds[name]
            ds[name] = Dataset(np.asarray(arr, dtype=old.data.dtype), old.units, old.dims)
        dst.write(dataclasses.replace(p, datasets=ds, provenance={}))
    return dst


def _read(store, key, name):
    return np.asarray(store.read(key).datasets[name].data)


def _lgs_block(pm, name):
    rows = [s.name for s in pm.wfs if s.kind == "lgs"]
    sizes = [pm.slope_slices[n].stop - pm.slope_slices[n].start for n in rows]
    i = rows.index(name)
    return slice(sum(sizes[:i]), sum(sizes[: i + 1]))


def _failed(checks) -> set[str]:
    return {n for n, c in checks.items() if not c.passed}


def test_every_stored_pattern_is_judged_and_the_correct_products_pass(mini_cfg, base):
    store, nominal, pm, found = base
    assert len(found) == 21  # 6 LGS: 6 one-missing + 15 two-missing patterns
    checks, figures = _pass(mini_cfg, store, nominal, pm, list(found), found)
    assert not _failed(checks), [checks[n].describe() for n in _failed(checks)]
    for p, key in found.items():
        lab = _label(p)
        for what in ("factors", "missing_wfs_weight", "polc_h_consistent", "ttf_blind",
                     "model_residual_ratio"):  # fmt: skip
            c = checks[f"degraded_{lab}_{what}"]
            assert key in c.products, c  # each check names the store keys it read
        assert figures[lab]["key"] == key
    # the exact update of its own factors, to rounding; zero weight on the lost WFS
    assert max(checks[f"degraded_{_label(p)}_factors"].value for p in found) < 1e-12
    assert max(checks[f"degraded_{_label(p)}_missing_wfs_weight"].value for p in found) == 0.0


def test_two_patterns_matrices_swapped_fail(mini_cfg, base, tmp_path):
    store, nominal, pm, found = base
    k1, k2 = found[P1], found[P2]
    swap = {k1: {n: _read(store, k2, n) for n in ("Mc", "H")},
            k2: {n: _read(store, k1, n) for n in ("Mc", "H")}}  # fmt: skip
    st = _mutated(store, tmp_path, swap)
    checks, _ = _pass(mini_cfg, st, nominal, pm, [P1, P2, P14], found)
    failed = _failed(checks)
    for p in (P1, P2):
        lab = _label(p)
        assert {f"degraded_{lab}_factors", f"degraded_{lab}_missing_wfs_weight"} <= failed
    assert not {n for n in failed if n.startswith(f"degraded_{_label(P14)}_")}


def test_nominal_command_matrix_under_a_degraded_key_fails(mini_cfg, base, tmp_path):
    store, nominal, pm, found = base
    st = _mutated(store, tmp_path, {found[P14]: {"Mc": nominal.mc, "H": nominal.h}})
    checks, _ = _pass(mini_cfg, st, nominal, pm, [P14], found)
    lab = _label(P14)
    assert {f"degraded_{lab}_factors", f"degraded_{lab}_missing_wfs_weight"} <= _failed(checks)
    assert checks[f"degraded_{lab}_missing_wfs_weight"].value > 0.3


def test_sign_flipped_block_fails_even_with_a_consistent_h(mini_cfg, base, tmp_path):
    # LGSWFS3's block of the LGSWFS1-lost matrix sign-flipped, H rebuilt consistently
    # (H = I − Mc D_DM): the POLC check is satisfied, the factors and the runner's model
    # are not.
    store, nominal, pm, found = base
    mc = _read(store, found[P1], "Mc").copy()
    mc[:, _lgs_block(pm, "LGSWFS3")] *= -1.0
    h = np.eye(mc.shape[0]) - mc @ nominal.d_dm
    st = _mutated(store, tmp_path, {found[P1]: {"Mc": mc, "H": h}})
    checks, _ = _pass(mini_cfg, st, nominal, pm, [P1], found)
    lab = _label(P1)
    failed = _failed(checks)
    assert f"degraded_{lab}_factors" in failed
    assert f"degraded_{lab}_model_residual_ratio" in failed
    assert f"degraded_{lab}_polc_h_consistent" not in failed


def test_nominal_with_the_lost_columns_zeroed_fails(mini_cfg, base, tmp_path):
    # The naive degraded matrix: the nominal Mc with the lost LGS's columns set to zero
    # (no re-optimisation for the remaining LGS), H consistent. Blind to the lost WFS,
    # TT/focus-blind, POLC-consistent; its own factors and the runner's optimum of the
    # pattern reject it.
    store, nominal, pm, found = base
    mc = nominal.mc.copy()
    for name in ("LGSWFS1", "LGSWFS4"):
        mc[:, _lgs_block(pm, name)] = 0.0
    h = np.eye(mc.shape[0]) - mc @ nominal.d_dm
    st = _mutated(store, tmp_path, {found[P14]: {"Mc": mc, "H": h}})
    checks, _ = _pass(mini_cfg, st, nominal, pm, [P14], found)
    lab = _label(P14)
    failed = _failed(checks)
    assert {f"degraded_{lab}_factors", f"degraded_{lab}_model_residual_ratio"} <= failed
    for ok in ("missing_wfs_weight", "polc_h_consistent", "ttf_blind"):
        assert f"degraded_{lab}_{ok}" not in failed


@pytest.mark.slow
def test_validate_judges_every_pattern_and_loops_the_seeds_one(mini_cfg, base, tmp_path):
    # default selection ``rotate``: the seed's one-missing pattern in closed loop (seed 1:
    # the second in the plan's order, LGSWFS2 lost), every pattern judged algebraically
    store, nominal, pm, found = base
    good = validate(mini_cfg, store, ELEV, seed=1)
    names = {c.name for c in good.checks}
    for p in found:
        assert f"degraded_{_label(p)}_model_residual_ratio" in names
        looped = f"degraded_{_label(p)}_reference_residual_ratio" in names
        assert looped == (p == P2), p
    loop = [c for c in good.checks if c.name.startswith(f"degraded_{_label(P2)}_loop")]
    assert loop and found[P2] in loop[0].products
    by_name = {c.name: c for c in good.checks}  # the same (airmass-scaled) limits
    for name in ("field_strehl_k_tt_removed_min", "reference_residual_ratio"):
        assert by_name[f"degraded_{_label(P2)}_{name}"].threshold == by_name[name].threshold
    assert good.passed, good.summary()
    assert good.products[f"command_matrix/{_label(P14)}"] == found[P14]
    k1, k2 = found[P1], found[P2]
    swap = {k1: {n: _read(store, k2, n) for n in ("Mc", "H")},
            k2: {n: _read(store, k1, n) for n in ("Mc", "H")}}  # fmt: skip
    bad = validate(mini_cfg, _mutated(store, tmp_path, swap), ELEV, seed=0,
                   degraded_patterns="none")  # fmt: skip
    assert not bad.passed
    assert {c.name for c in bad.failed} >= {f"degraded_{_label(P1)}_factors",
                                            f"degraded_{_label(P2)}_factors"}  # fmt: skip
    assert all(c.name.startswith("degraded_") for c in bad.failed)


def test_cli_refuses_an_unknown_pattern_selection(mini_path, tmp_path):
    from typer.testing import CliRunner

    from morfeo_calib.cli.app import app

    res = CliRunner().invoke(app, ["validate", "--config", str(mini_path), "--store",
                                   str(tmp_path), "--degraded-patterns", "some"])  # fmt: skip
    assert res.exit_code == 2, res.output
    assert "--degraded-patterns" in res.output and "one_missing" in res.output
    assert "Traceback" not in res.output
