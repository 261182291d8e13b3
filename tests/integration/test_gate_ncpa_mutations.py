"""The gate's checks of the NCPA LUT (``ncpa_lut_*``) and of the Ref gain table
(``ref_gain_lut_*``) against mutated products (issue 29).

Each mutation is written into the store under the product's own key (checksums valid:
:meth:`Store.write` recomputes them), the checks read it from there as the gate does
(:func:`~morfeo_calib.runner.ncpa_checks.ncpa_lut_checks`,
:func:`~morfeo_calib.runner.ref_gain_checks.ref_gain_checks`), then the original is put
back. Every mutation must fail a *named* check; the correct products pass them all, with
their margins asserted.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.pipeline.build import plan
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.product import Dataset
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.ncpa_checks import (
    MAX_PUPIL_FIT_RESIDUAL,
    MAX_RELATIVE_RESIDUAL,
    ncpa_lut_checks,
)
from morfeo_calib.runner.ref_gain_checks import MAX_LOG2_GAIN_ERROR, ref_gain_checks

ELEV = 60.0
TABLES = ("ncpa_lut", "ref_gain_lut")


@pytest.fixture(scope="module")
def tables_store(ncpa_store):
    """The session's store with the NCPA LUT and the Ref gain table (tests/conftest.py);
    each mutation puts the original product back."""
    return ncpa_store


@pytest.fixture(scope="module")
def products(mini_cfg, tables_store):
    return load_products(mini_cfg, tables_store, ELEV)


def _key(cfg, store, stage: str) -> str:
    items = plan(cfg, default_graph(), store, [stage], [{}])
    return next(it.key for it in items if it.stage.name == stage)


def run_checks(cfg, store, products):
    mc_key = products.keys["command_matrix"]
    lut, _ = ncpa_lut_checks(cfg, store, ELEV, products.mc, mc_key, products.m2c)
    gain, _ = ref_gain_checks(cfg, store, products.truth, zenith_from_elevation(ELEV))
    return lut + gain


def _with_mutation(cfg, store, stage: str, mutate, products):
    """The checks with ``stage``'s product mutated (``mutate(datasets) -> {name: array}``)
    in the store under its own key; the original is written back afterwards."""
    key = _key(cfg, store, stage)
    original = store.read(key)
    datasets = dict(original.datasets)
    for name, data in mutate({k: np.asarray(v.data) for k, v in datasets.items()}).items():
        old = datasets[name]
        datasets[name] = Dataset(np.asarray(data, dtype=old.data.dtype), old.units, old.dims)
    store.write(dataclasses.replace(original, datasets=datasets, provenance={}))
    try:
        assert store.read(key).datasets.keys() == original.datasets.keys()
        return run_checks(cfg, store, products)
    finally:
        store.write(original)


def _lut_sign(d):
    return {"coefficients": -d["coefficients"], "modal_offsets": -d["modal_offsets"]}


def _lut_transposed(d):  # elevation <-> sodium altitude, the axes datasets left as they are
    return {n: np.swapaxes(d[n], 0, 2) for n in ("coefficients", "modal_offsets")}


def _lut_rolled(d):  # one derotation node along the periodic axis
    return {n: np.roll(d[n], 1, axis=1) for n in ("coefficients", "modal_offsets")}


def _lut_node_30_at_60(d, cfg):
    nodes = list(cfg.ncpa.elevation_nodes_deg)
    i30, i60 = nodes.index(30.0), nodes.index(60.0)
    out = {}
    for n in ("coefficients", "modal_offsets"):
        a = d[n].copy()
        a[i60] = a[i30]
        out[n] = a
    return out


def _lut_slope_images_x_y(d, cfg):  # LGSWFS1's slope images with x and y exchanged
    name = f"slope_images/{next(w.name for w in cfg.wfs if w.kind == 'lgs')}"
    g = d[name]
    h = g.shape[0] // 2
    return {name: np.concatenate([g[h:], g[:h]])}


def _lut_elevation_axis_shifted(d):  # entries labelled 10° higher than computed
    return {"axes/elevation_deg": d["axes/elevation_deg"] - 10.0}


# (id, stage, mutate(datasets, cfg), checks of which at least one must fail)
MUTATIONS = [
    ("lut_sign_flipped", "ncpa_lut", lambda d, c: _lut_sign(d),
     ["ncpa_lut_nodes", "ncpa_lut_el60_rot100_na90km"]),
    ("lut_axes_transposed", "ncpa_lut", lambda d, c: _lut_transposed(d), ["ncpa_lut_axes"]),
    ("lut_rolled_one_derotation_node", "ncpa_lut", lambda d, c: _lut_rolled(d),
     ["ncpa_lut_nodes", "ncpa_lut_el60_rot100_na90km"]),
    ("lut_node_30_at_60", "ncpa_lut", _lut_node_30_at_60,
     ["ncpa_lut_nodes", "ncpa_lut_el60_rot100_na90km"]),
    ("ref_gain_x3", "ref_gain_lut", lambda d, c: {"gain": 3.0 * d["gain"]},
     ["ref_gain_lut_optimum_100hz"]),
    ("ref_gain_transposed", "ref_gain_lut", lambda d, c: {"gain": d["gain"].T},
     ["ref_gain_lut_axes"]),
    ("ref_gain_reversed_in_magnitude", "ref_gain_lut", lambda d, c: {"gain": d["gain"][::-1]},
     ["ref_gain_lut_order"]),
    # of our own
    ("lut_slope_images_x_y_swapped", "ncpa_lut", _lut_slope_images_x_y,
     ["ncpa_lut_el60_rot100_na90km", "ncpa_lut_el36_rot36_na82km"]),
    ("lut_modal_images_sign_flipped", "ncpa_lut", lambda d, c: {
        "modal_images": -d["modal_images"]}, ["ncpa_lut_pupil_dm_fit"]),
    ("lut_elevation_axis_shifted_10", "ncpa_lut", lambda d, c: _lut_elevation_axis_shifted(d),
     ["ncpa_lut_axes"]),
    ("ref_gain_rates_rolled", "ref_gain_lut", lambda d, c: {"gain": np.roll(d["gain"], 1, 1)},
     ["ref_gain_lut_optimum_100hz", "ref_gain_lut_optimum_13_9hz"]),
    ("ref_gain_sign_of_one_node", "ref_gain_lut",
     lambda d, c: {"gain": np.where(np.arange(d["gain"].size).reshape(d["gain"].shape) == 7,
                                    -d["gain"], d["gain"])},
     ["ref_gain_lut_sign"]),
]  # fmt: skip


def test_correct_tables_pass_with_margin(mini_cfg, tables_store, products):
    checks = run_checks(mini_cfg, tables_store, products)
    failed = [c.describe() for c in checks if not c.passed]
    assert not failed, failed
    names = {c.name for c in checks}
    assert {"ncpa_lut_axes", "ncpa_lut_nodes", "ncpa_lut_pupil_dm_fit", "ref_gain_lut_axes",
            "ref_gain_lut_sign", "ref_gain_lut_order"} <= names  # fmt: skip
    conds = [c for c in checks if c.name.startswith("ncpa_lut_el")]
    assert len(conds) == 10  # 8 corners, the centre, the gate's condition
    rates = [c for c in checks if c.name.startswith("ref_gain_lut_optimum_")]
    assert len(rates) == len(mini_cfg.ncpa.ref_gain.frame_rates_hz)
    # measured: conditions ≤ 0.0096 (interpolation); gains 0.457 in |log2| since the
    # table's noise became the windowed CoG of issue 31 (pixelated spot, CoG gain,
    # flux-noise correction) while the runner's NGS noise is still its analytic window
    # formula: a known disagreement of the two models (×1.37 in gain, a thin margin left
    # to the threshold), to be closed by a windowed-CoG noise of the runner's own; the
    # mutations below (×3: 1.58) stay far outside
    assert max(c.value for c in conds) < 0.3 * MAX_RELATIVE_RESIDUAL
    assert max(c.value for c in rates) < MAX_LOG2_GAIN_ERROR
    fit = next(c for c in checks if c.name == "ncpa_lut_pupil_dm_fit")  # measured 0.035
    assert fit.value < 0.2 * MAX_PUPIL_FIT_RESIDUAL
    lut_key, gain_key = (_key(mini_cfg, tables_store, s) for s in TABLES)
    for c in checks:  # every check names the products it read
        assert (lut_key if c.name.startswith("ncpa_lut") else gain_key) in c.products, c
    gate = next(c for c in conds if c.name == "ncpa_lut_el60_rot100_na90km")
    assert products.keys["command_matrix"] in gate.products


def test_the_suite_has_a_mutation_of_each_kind():
    ids = [m[0] for m in MUTATIONS]
    assert len(set(ids)) == len(ids) and len(ids) >= 10


@pytest.mark.parametrize("name,stage,mutate,expected", MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_mutation_fails_a_named_check(mini_cfg, tables_store, products, name, stage, mutate,
                                      expected):  # fmt: skip
    checks = _with_mutation(mini_cfg, tables_store, stage, lambda d: mutate(d, mini_cfg),
                            products)  # fmt: skip
    failed = {c.name for c in checks if not c.passed}
    assert failed & set(expected), (name, sorted(failed))
    family = "ncpa_lut" if stage == "ncpa_lut" else "ref_gain_lut"
    assert all(n.startswith(family) for n in failed), (name, sorted(failed))


def test_a_measured_table_is_judged_against_its_file(mini_cfg, tables_store, products, tmp_path):
    """With ``ncpa.lgs_table_path`` the measurement is the truth: the LUT built from it
    passes (the runner's own trilinear interpolation of the file's nodes), its sign
    flipped under its own key fails."""
    import h5py

    from morfeo_calib.ncpa.measured import file_sha256
    from morfeo_calib.pipeline.build import run_plan
    from morfeo_calib.pipeline.executors import make_executor

    rng = np.random.default_rng(3)
    path = tmp_path / "table.h5"
    with h5py.File(path, "w") as f:
        f["elevation_deg"] = np.array([35.0, 55.0, 75.0])
        f["derotation_deg"] = np.arange(6) * 60.0
        f["sodium_altitude_m"] = np.array([88e3, 92e3])
        f["noll"] = np.array([5, 8])
        f["coefficients"] = 30e-9 * rng.standard_normal((3, 6, 2, 2))
    ncpa = mini_cfg.ncpa.model_copy(
        update={"lgs_terms": (), "lgs_table_path": str(path), "lgs_table_sha256": file_sha256(path)}
    )
    cfg = mini_cfg.model_copy(update={"ncpa": ncpa})  # fmt: skip
    run_plan(cfg, plan(cfg, default_graph(), tables_store, ["ncpa_lut"], [{}]), tables_store,
             make_executor(workers=1))  # fmt: skip
    mc, mc_key = products.mc, products.keys["command_matrix"]
    good, fig = ncpa_lut_checks(cfg, tables_store, ELEV, mc, mc_key)
    assert fig["truth"] == "measured_table" and len(good) == 12
    assert all(c.passed for c in good), [c.describe() for c in good if not c.passed]
    assert max(c.value for c in good) < 0.3 * MAX_RELATIVE_RESIDUAL
    key = _key(cfg, tables_store, "ncpa_lut")
    original = tables_store.read(key)
    ds = dict(original.datasets)
    ds["coefficients"] = Dataset(-ds["coefficients"].data, "m", ds["coefficients"].dims)
    tables_store.write(dataclasses.replace(original, datasets=ds, provenance={}))
    try:
        bad, _ = ncpa_lut_checks(cfg, tables_store, ELEV, mc, mc_key)
    finally:
        tables_store.write(original)
    failed = {c.name for c in bad if not c.passed}
    assert "ncpa_lut_nodes" in failed and "ncpa_lut_el60_rot100_na90km" in failed


def test_a_stored_preset_is_judged_against_its_lut_and_the_runners_truth(mini_cfg, tables_store):
    """What ``ncpa preset`` writes for the RTC at the gate's elevation is judged: equal
    to the preset of the LUT it names, and close to the runner's own NCPA; a preset
    flipped under its own key fails both."""
    from morfeo_calib.ncpa.lut import NCPALut
    from morfeo_calib.ncpa.preset import make_preset
    from morfeo_calib.runner.ncpa_checks import head_lut_key, stored_preset_checks

    store = tables_store
    lut = NCPALut.from_product(store.read(head_lut_key(mini_cfg, store)))
    preset = make_preset(mini_cfg, lut, ELEV, 100.0, 92000.0)
    store.write(preset)
    name = f"ncpa_preset_{preset.key[:12]}"
    checks = {c.name: c for c in stored_preset_checks(mini_cfg, store, ELEV)}
    assert checks[f"{name}_lut"].passed and checks[f"{name}_lut"].value < 1e-9
    assert checks[f"{name}_truth"].passed
    assert preset.key in checks[f"{name}_truth"].products
    assert not [c for c in stored_preset_checks(mini_cfg, store, 45.0) if name in c.name]
    datasets = dict(preset.datasets)
    old = datasets["lgs/coefficients"]
    datasets["lgs/coefficients"] = Dataset(-np.asarray(old.data), old.units, old.dims)
    store.write(dataclasses.replace(preset, datasets=datasets, provenance={}))
    try:
        bad = {c.name: c for c in stored_preset_checks(mini_cfg, store, ELEV)}
        assert not bad[f"{name}_lut"].passed and not bad[f"{name}_truth"].passed
    finally:
        store.write(preset)
