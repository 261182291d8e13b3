"""``morfeo-calib pupil estimate``: runner flux maps, measured files, refusals, and the
estimate applied by ``build`` (``pupil.apply.effective_config``)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.products.store import Store
from morfeo_calib.pupil.apply import effective_config
from morfeo_calib.pupil.fit import FluxMap
from morfeo_calib.pupil.flux_io import read_flux, write_flux
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import run


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    """mini with LGSWFS1's true pupil image 0.3 subaperture off along u."""

    def edit(d):
        d["validation"] = {"true_wfs_pupil": {"LGSWFS1": {"shift_x_subap": 0.3}}}

    path = tmp_path_factory.mktemp("pupil") / "shifted.yaml"
    path.write_text(mutated_yaml(MINI, edit))
    return path


@pytest.fixture(scope="module")
def runner_run(shifted, tmp_path_factory):
    d = tmp_path_factory.mktemp("pupil_run")
    store, flux = d / "store", d / "flux.h5"
    r = run(
        "pupil", "estimate", "--config", str(shifted), "--store", str(store), "--from-runner",
        "--wfs", "LGSWFS1", "--wfs", "LGSWFS3", "--save-measured", str(flux),
    )  # fmt: skip
    return r, store, flux


def test_runner_estimate_is_valid_and_build_applies_it(shifted, runner_run):
    """Valid, but unverified: LGSWFS1's map (0.3 subaperture off) also fits rotated by
    180° (−0.3), and LGSWFS4 has the same lenslets (issue 30) — build applies it only
    when accepted; LGSWFS3 (no shift, LGSWFS6's lenslets) is unverified too."""
    r, store, _ = runner_run
    assert r.returncode == 0, r.stdout + r.stderr
    assert "LGSWFS1" in r.stdout and "valid estimate" in r.stdout
    assert "unverified" in r.stdout and "--accept-unverified" in r.stdout
    meta = Store(store, create=False).read(Store(store).entries("pupil_registration")[0].key)
    why = meta.metadata["wfs"]["LGSWFS1"]["unverified"]
    assert "rotated by 180°" in why and "LGSWFS4 (same lenslets)" in why
    assert "LGSWFS6 (same lenslets)" in meta.metadata["wfs"]["LGSWFS3"]["unverified"]
    cfg, notes = effective_config(load_config(shifted), Store(store, create=False))
    assert cfg == load_config(shifted) and not any(n.applied for n in notes)
    assert all("unverified" in n.describe() for n in notes)
    cfg, notes = effective_config(
        load_config(shifted), Store(store, create=False), accept_unverified=True
    )
    by = {n.wfs: n for n in notes}
    assert by["LGSWFS1"].applied and not by["LGSWFS3"].applied  # LGSWFS3: below threshold
    reg = cfg.wfs[0].pupil_registration
    assert abs(reg.shift_x_subap - 0.3) <= 0.02 and abs(reg.shift_y_subap) <= 0.02
    assert cfg.wfs[2].pupil_registration == load_config(shifted).wfs[2].pupil_registration
    # the gate's truth keeps the file's (LGSWFS1 is named there already)
    assert cfg.validation.true_wfs_pupil["LGSWFS1"].shift_x_subap == 0.3


def test_measured_file_round_trip(shifted, runner_run, tmp_path):
    _, _, flux = runner_run
    maps = read_flux(flux)
    assert [m.wfs for m in maps] == ["LGSWFS1", "LGSWFS3"]
    r = run(
        "pupil", "estimate", "--config", str(shifted), "--store", str(tmp_path / "s"),
        "--measured", str(flux),
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_corrupted_map_is_refused_with_exit_3(shifted, runner_run, tmp_path):
    _, _, flux = runner_run
    bad = tmp_path / "bad.h5"
    bad.write_bytes(flux.read_bytes())
    with h5py.File(bad, "r+") as f:
        f["LGSWFS1/flux"][4, 4] = 1e289  # the checksum attribute is left as written
    r = run(
        "pupil", "estimate", "--config", str(shifted), "--store", str(tmp_path / "s"),
        "--measured", str(bad),
    )  # fmt: skip
    assert r.returncode == 3, r.stdout + r.stderr
    assert "LGSWFS1/flux" in r.stderr + r.stdout and "checksum" in r.stderr + r.stdout
    assert not (tmp_path / "s").exists()  # nothing written


def _write_raw(path, **datasets):
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "morfeo_calib.subaperture_flux"
        f.attrs["version"] = 1
        g = f.create_group("LGSWFS1")
        for k, v in datasets.items():
            g.create_dataset(k, data=v)


@pytest.mark.parametrize(
    "datasets, words",
    [
        ({"flux": np.ones((10, 10))}, "missing dataset 'flux_std'"),
        ({"flux": np.ones((10, 10)), "flux_std": np.zeros((10, 10))}, "std[0, 0] = 0"),
        ({"flux": np.ones((10, 10)), "flux_std": np.ones((10, 9))}, "flux_std: shape (10, 9)"),
        ({"flux": np.ones((8, 8)), "flux_std": np.ones((8, 8))}, "flux has shape (8, 8)"),
    ],
)
def test_bad_input_exits_2_naming_the_field(tmp_path, datasets, words):
    path = tmp_path / "bad.h5"
    _write_raw(path, **datasets)
    r = run(
        "pupil", "estimate", "--config", str(MINI), "--store", str(tmp_path / "s"),
        "--measured", str(path),
    )  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert words in r.stdout + r.stderr
    assert "Traceback" not in r.stderr


def test_neither_source_is_a_usage_error(tmp_path):
    r = run("pupil", "estimate", "--config", str(MINI), "--store", str(tmp_path / "s"))
    assert r.returncode == 2 and "--measured" in r.stdout + r.stderr


def test_a_map_the_pupil_model_cannot_explain_is_stored_invalid_exit_1(tmp_path):
    """A flat map (every lenslet equally lit): χ²/dof far above its limit, exit 1, the
    product is stored invalid and build applies nothing."""
    path = tmp_path / "flat.h5"
    write_flux(path, [FluxMap("LGSWFS1", np.full((10, 10), 1000.0), np.full((10, 10), 30.0))])
    store = tmp_path / "s"
    r = run(
        "pupil", "estimate", "--config", str(MINI), "--store", str(store), "--measured", str(path)
    )
    assert r.returncode == 1, r.stdout + r.stderr
    assert "χ²/dof" in r.stdout + r.stderr
    cfg, notes = effective_config(load_config(MINI), Store(store, create=False))
    assert not any(n.applied for n in notes) and "χ²/dof" in notes[0].describe()
    assert cfg == load_config(MINI)
