"""``morfeo-calib ncpa preset|update|ref-gain`` end to end on mini: the preset of an
off-node condition from the model LUT, its refusals (outside the table, above the safety
limit) leaving nothing behind, a telemetry update that writes a new version pointing at
its parent (which the next preset uses), refused telemetry (NaN, wrong shape), and the
Ref gain lookup."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.model import lgs_coefficients
from morfeo_calib.ncpa.telemetry import Observation, write_telemetry
from morfeo_calib.products.hdf5io import read_product
from morfeo_calib.products.store import Store
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import run

COND = ("--elevation", "57.0", "--derotation", "100.0", "--sodium-altitude", "92000")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph

    cfg = load_config(MINI)
    store = Store(tmp_path_factory.mktemp("ncpa_store"))
    items = plan(cfg, default_graph(), store, ["ncpa_lut", "ref_gain_lut"], [{}])
    run_plan(cfg, items, store, make_executor(workers=1))
    return store.root


@pytest.fixture
def store(built, tmp_path):
    dst = tmp_path / "store"
    shutil.copytree(built, dst)
    return dst


def _preset(store, *extra, config=MINI):
    return run("ncpa", "preset", "--config", str(config), "--store", str(store), *COND, *extra)


def _lut(store):
    (e,) = Store(store).entries("ncpa_lut")
    return NCPALut.from_product(Store(store).read(e.key))


def test_preset_of_an_off_node_condition(store, tmp_path):
    out = tmp_path / "preset.h5"
    r = _preset(store, "--out", str(out), "--asterism-rotation", "12")
    assert r.returncode == 0, r.stderr
    (e,) = Store(store).entries("ncpa_preset")
    p = Store(store).read(e.key)
    assert read_product(out).key == p.key
    assert p.conditions == {
        "elevation_deg": 57.0,
        "derotation_deg": 100.0,
        "sodium_altitude_m": 92000.0,
        "asterism_rotation_deg": 12.0,
    }
    lut = _lut(store)
    assert p.metadata["lut_key"] == lut.key and p.metadata["lut_version"] == 1
    cfg = load_config(MINI)
    truth = lgs_coefficients(cfg.ncpa, lut.basis_noll, 57.0, 100.0, 92000.0, 90000.0)
    got = p.datasets["lgs/coefficients"].data
    # off-node: the trilinear interpolation is within its own error bound of the model
    assert np.linalg.norm(got - truth) <= p.metadata["interpolation_error_nm"] * 1e-9
    np.testing.assert_allclose(p.datasets["lgs/modal_offsets"].data, lut.modal_images @ got)
    for w in ("LGSWFS1", "LGSWFS6"):
        np.testing.assert_allclose(
            p.datasets[f"lgs/slope_offsets/{w}"].data, lut.slope_images[w] @ got
        )
    assert {f"ref/slope_offsets/REFWFS{i}" for i in (1, 2, 3)} <= set(p.datasets)


@pytest.mark.parametrize(
    "args, message",
    [
        (("--elevation", "25.0"), "elevation 25° is outside the table"),
        (("--elevation", "91.5"), "--elevation 91.5° is outside (0°, 90°]"),  # not clamped
        (("--sodium-altitude", "70000"), "sodium altitude 70000 m is outside"),
    ],
)
def test_preset_outside_the_table_is_refused(store, tmp_path, args, message):
    before = {e.key for e in Store(store).entries()}
    out = tmp_path / "preset.h5"
    cond = dict(zip(COND[::2], COND[1::2], strict=True))
    cond.update(dict(zip(args[::2], args[1::2], strict=True)))
    r = run(
        "ncpa",
        "preset",
        "--config",
        str(MINI),
        "--store",
        str(store),
        *[x for kv in cond.items() for x in kv],
        "--out",
        str(out),
    )
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert {e.key for e in Store(store).entries()} == before and not out.exists()


def test_preset_above_the_safety_limit_is_refused(store, tmp_path):
    cfg = tmp_path / "low.yaml"
    cfg.write_text(mutated_yaml(MINI, lambda d: d["ncpa"].update(max_preset_rms_nm=10.0)))
    r = _preset(store, config=cfg)
    assert r.returncode == 2 and "exceeds ncpa.max_preset_rms_nm 10 nm" in r.stderr, r.stderr
    assert not Store(store).entries("ncpa_preset")


def _telemetry(lut, i, bias):
    """An observation dwelling at one node: the LUT plus ``bias`` [m on the basis]."""
    rng = np.random.default_rng(i)
    n = 50
    node = lut.axes.nodes()[2, 4, 2]  # (50°, 60°, 90 km)
    c = lut.coefficients[2, 4, 2] + bias + 1e-9 * rng.standard_normal((n, len(lut.basis_noll)))
    return Observation(
        f"obs{i}",
        40.0 + np.arange(n),
        c @ lut.modal_images.T,
        np.full(n, node[0]),
        np.full(n, node[1]),
        np.full(n, node[2]),
        np.ones(n, bool),
        lut.dm_modes,
    )


def test_update_writes_a_new_version_the_next_preset_uses(store, tmp_path):
    lut = _lut(store)
    bias = np.zeros(len(lut.basis_noll))
    bias[0] = 8e-9
    files = [write_telemetry(tmp_path / f"t{i}.h5", _telemetry(lut, i, bias)) for i in range(6)]
    r = run(
        "ncpa",
        "update",
        "--config",
        str(MINI),
        "--store",
        str(store),
        *[x for f in files for x in ("--telemetry", str(f))],
    )
    assert r.returncode == 0, r.stderr
    assert "version 2" in r.stdout and "1 cells updated" in r.stdout
    entries = Store(store).entries("ncpa_lut")
    assert len(entries) == 2  # the parent is left as it was
    child = next(e for e in entries if e.inputs.get("parent"))
    assert child.inputs["parent"] == lut.key
    new = NCPALut.from_product(Store(store).read(child.key))
    assert new.version == 2 and new.root_key == lut.key and new.counts[2, 4, 2] == 6
    np.testing.assert_allclose(
        new.coefficients[2, 4, 2] - lut.coefficients[2, 4, 2], bias, atol=1e-9
    )
    assert np.array_equal(new.coefficients[3], lut.coefficients[3])
    r = _preset(store)
    assert r.returncode == 0 and "(version 2)" in r.stdout.replace("\n", " "), r.stdout
    # the same telemetry again: the change is now below min_change_nm, no update issued
    r = run(
        "ncpa",
        "update",
        "--config",
        str(MINI),
        "--store",
        str(store),
        *[x for f in files for x in ("--telemetry", str(f))],
    )
    assert r.returncode == 0 and "no update issued" in r.stdout
    assert len(Store(store).entries("ncpa_lut")) == 2


def test_bad_telemetry_is_refused_and_nothing_written(store, tmp_path):
    lut = _lut(store)
    good = write_telemetry(tmp_path / "good.h5", _telemetry(lut, 0, 0.0))
    nan = tmp_path / "nan.h5"
    shutil.copy(good, nan)
    with h5py.File(nan, "r+") as f:
        f["modal_offsets"][3, 1] = np.nan
    short = tmp_path / "short.h5"
    shutil.copy(good, short)
    with h5py.File(short, "r+") as f:
        del f["elevation_deg"]
        f["elevation_deg"] = np.full(10, 50.0)
    before = {e.key for e in Store(store).entries()}
    for bad, msg in ((nan, "non-finite"), (short, "elevation_deg must have shape")):
        r = run(
            "ncpa",
            "update",
            "--config",
            str(MINI),
            "--store",
            str(store),
            "--telemetry",
            str(good),
            "--telemetry",
            str(bad),
        )
        assert r.returncode == 2 and msg in r.stderr, r.stderr
    assert {e.key for e in Store(store).entries()} == before


def test_ref_gain_lookup(store):
    r = run(
        "ncpa",
        "ref-gain",
        "--config",
        str(MINI),
        "--store",
        str(store),
        "--r-mag",
        "16.8",
        "--rate",
        "100",
    )
    assert r.returncode == 0 and "Ref gain" in r.stdout, r.stderr
    r = run(
        "ncpa",
        "ref-gain",
        "--config",
        str(MINI),
        "--store",
        str(store),
        "--r-mag",
        "23",
        "--rate",
        "100",
    )
    assert r.returncode == 2 and "fainter" in r.stderr


def _table_yaml(tmp_path, table):
    from morfeo_calib.ncpa.measured import file_sha256

    def edit(d):
        d["ncpa"].pop("lgs_terms", None)
        d["ncpa"].update(lgs_table_path=str(table), lgs_table_sha256=file_sha256(table))

    cfg = tmp_path / "table.yaml"
    cfg.write_text(mutated_yaml(MINI, edit))
    return cfg


def test_build_from_a_fits_table_and_its_refusal(store, tmp_path):
    """``build ncpa_lut`` from a measured FITS table; a NaN in it: exit 2, nothing written."""
    from morfeo_calib.ncpa.measured import write_lgs_table_fits

    el, rot, na = np.array([40.0, 60.0, 80.0]), np.arange(8) * 45.0, np.array([85e3, 95e3])
    c = 2e-8 * np.random.default_rng(0).standard_normal((3, 8, 2, 2))
    good = write_lgs_table_fits(tmp_path / "good.fits", el, rot, na, (5, 6), c)
    bad_c = c.copy()
    bad_c[2, 3, 1, 0] = np.nan
    bad = write_lgs_table_fits(tmp_path / "bad.fits", el, rot, na, (5, 6), bad_c)
    before = {e.key for e in Store(store).entries()}
    r = run("build", "ncpa_lut", "--config", str(_table_yaml(tmp_path, bad)), "--store", str(store))
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "bad.fits" in r.stderr and "non-finite" in r.stderr and "Traceback" not in r.stderr
    assert {e.key for e in Store(store).entries()} == before
    r = run(
        "build", "ncpa_lut", "--config", str(_table_yaml(tmp_path, good)), "--store", str(store)
    )
    assert r.returncode == 0, r.stderr
    new = [e for e in Store(store).entries("ncpa_lut") if e.key not in before]
    assert len(new) == 1
    p = Store(store).read(new[0].key)
    assert p.metadata["source"] == "measured_table"
    np.testing.assert_array_equal(p.datasets["coefficients"].data[..., 1], c[..., 1])
