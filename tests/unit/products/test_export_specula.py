"""SPECULA export: the slope-order, unit and filter mappings, and the FITS files written.

SPECULA itself is not needed here (tests/peer/test_specula_export.py restores the files
with SPECULA's own classes). The truths: a hand-enumerated column-major order, the
invariance of ``R·D`` under the mapping (permutation and scalings cancel), the transfer
function of a filter evaluated from both coefficient conventions, and astropy's own
checksum verification.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from morfeo_calib.products.export_specula import (
    ARCSEC,
    FITS_UNITS,
    ExportError,
    WfsSlopes,
    export_specula,
    fits_unit,
    iir_to_specula,
    intmat_to_specula,
    recmat_to_specula,
    slopes_from_specula,
    slopes_to_specula,
    specula_slope_order,
    specula_subaperture_order,
)
from morfeo_calib.products.product import Dataset, Product
from morfeo_calib.products.store import Store

fits = pytest.importorskip("astropy.io.fits")
u = pytest.importorskip("astropy.units")

# a 3x3 lenslet grid without its corners; our row-major numbering of the valid ones:
#   . 0 .      column-major (SPECULA) visits column 0: 1; column 1: 0, 2, 4; column 2: 3
#   1 2 3
#   . 4 .
VALID = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)


def test_subaperture_order_is_column_major():
    assert specula_subaperture_order(VALID).tolist() == [1, 0, 2, 4, 3]


def test_slope_order_x_block_then_y_block_and_offsets():
    a = WfsSlopes("A", VALID, 2.0)
    b = WfsSlopes("B", np.ones((1, 2), dtype=bool), 4.0)
    perm, half = specula_slope_order([a, b])
    assert perm.tolist() == [1, 0, 2, 4, 3, 6, 5, 7, 9, 8] + [10, 11, 12, 13]
    assert np.allclose(half[:10], 1.0 * ARCSEC) and np.allclose(half[10:], 2.0 * ARCSEC)


def test_slopes_round_trip_and_units():
    geo = [WfsSlopes("A", VALID, 2.0), WfsSlopes("B", VALID.T, 16.1)]
    rng = np.random.default_rng(1)
    s = rng.standard_normal(20) * 1e-6
    spec = slopes_to_specula(s, geo)
    assert np.allclose(slopes_from_specula(spec, geo), s, rtol=0, atol=1e-20)
    # a tip of one half-FoV in x on subaperture (1,0) of A: ours index 1, SPECULA index 0
    s = np.zeros(20)
    s[1] = 1.0 * ARCSEC
    assert slopes_to_specula(s, geo)[0] == pytest.approx(1.0)


def test_intmat_and_recmat_mapping_keep_r_times_d():
    geo = [WfsSlopes("A", VALID, 2.0), WfsSlopes("B", VALID, 3.0)]
    rng = np.random.default_rng(2)
    d = rng.standard_normal((20, 4))  # rad/m
    r = np.linalg.pinv(d)  # m/rad
    d_s, r_s = intmat_to_specula(d, geo), recmat_to_specula(r, geo)
    assert np.allclose(r_s @ d_s, r @ d, atol=1e-12)
    # the response of SPECULA's slopes to 1 nm of mode k is our response to 1e-9 m, mapped
    s_ours = d @ np.array([0, 1e-9, 0, 0])
    assert np.allclose(d_s[:, 1], slopes_to_specula(s_ours, geo), rtol=1e-12, atol=0)
    # the reconstruction of SPECULA's slopes, in nm, is ours in metres times 1e9
    s = rng.standard_normal(20) * 1e-7
    assert np.allclose(r_s @ slopes_to_specula(s, geo), 1e9 * (r @ s), rtol=1e-10)


def test_mapping_refuses_wrong_slope_count():
    with pytest.raises(ExportError, match="12 slopes, the WFS geometry has 10"):
        intmat_to_specula(np.zeros((12, 3)), [WfsSlopes("A", VALID, 2.0)])


def _tf_ours(num, den, z):
    zi = 1.0 / z
    return sum(b * zi**i for i, b in enumerate(num)) / sum(a * zi**i for i, a in enumerate(den))


def _tf_specula(num, den, z):
    return sum(b * z**k for k, b in enumerate(num)) / sum(a * z**k for k, a in enumerate(den))


def test_integrator_is_speculas_from_gain_and_ff():
    ordnum, ordden, num, den = iir_to_specula([0.25], [1.0, -1.0], n_modes=3)
    assert num.tolist() == [[0.0, 0.25]] * 3 and den.tolist() == [[-1.0, 1.0]] * 3
    assert ordnum.tolist() == ordden.tolist() == [2, 2, 2]


@pytest.mark.parametrize(
    "num,den",
    [([0.4, -0.52, 0.153], [1.0, -1.995, 0.995]), ([0.3], [2.0, -1.0, 0.2]), ([0, 0, 1], [1])],
)
def test_iir_transfer_function_is_unchanged(num, den):
    _, _, ns, ds = iir_to_specula(num, den)
    for z in (np.exp(1j * w) for w in (0.1, 0.7, 2.0, 3.0)):
        assert _tf_specula(ns[0], ds[0], z) == pytest.approx(_tf_ours(num, den, z), rel=1e-12)


# ----------------------------------------------------------------------- a tiny store


def _complete(product: str, datasets: dict) -> dict:
    """``datasets`` plus a one-element placeholder, with the declared units and dims, for
    every required dataset of the product type that the export does not read (the
    store refuses an incomplete product)."""
    import fnmatch

    from morfeo_calib.products import registry

    out = {n: Dataset(*v) for n, v in datasets.items()}
    for spec in registry.get(product).datasets:
        if spec.required and not any(fnmatch.fnmatchcase(n, spec.pattern) for n in out):
            name = spec.pattern.replace("*", "W1", 1).replace("*", "DM")
            out[name] = Dataset(np.zeros((1,) * len(spec.dims)), spec.units, spec.dims)
    return out


def _prod(product, key, datasets, config_slice, inputs=None, metadata=None):
    return Product(
        product=product,
        key=key,
        datasets=_complete(product, datasets),
        config_sha256="c" * 64,
        config_slice=config_slice,
        inputs=inputs or {},
        conditions={"elevation_deg": 60.0},
        metadata=metadata or {},
    )


@pytest.fixture
def tiny_store(tmp_path):
    """interaction + reconstructor + projection + polc + command matrix + filters for two
    LGS WFSs (the VALID grid, FoV 2" and 4") and one DM of 3 modes."""
    rng = np.random.default_rng(3)
    wfs = [
        {"name": "W1", "kind": "lgs", "fov_arcsec": 2.0},
        {"name": "W2", "kind": "lgs", "fov_arcsec": 4.0},
        {"name": "N1", "kind": "lo", "fov_arcsec": 1.8},
    ]
    dms = [{"name": "DM", "n_modes": 3}]
    st = Store(tmp_path / "store")
    d1, d2 = rng.standard_normal((10, 3)), rng.standard_normal((10, 3))
    inter = _prod(
        "interaction",
        "inter0001",
        {
            "dm/W1/DM/modal": (d1, "rad/m", ("slope", "mode")),
            "dm/W2/DM/modal": (d2, "rad/m", ("slope", "mode")),
            "wfs/W1/valid": (VALID, "1", ("row", "column")),
            "wfs/W2/valid": (VALID, "1", ("row", "column")),
            "wfs/N1/valid": (np.ones((1, 1), bool), "1", ("row", "column")),
        },
        {"wfs": wfs, "dms": dms},
    )
    d = np.vstack([d1, d2])
    r = np.linalg.pinv(d)
    p = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    rec = _prod(
        "reconstructor",
        "rec00001",
        {"R": (r, "m/rad", ("layer_mode", "slope"))},
        {"wfs": wfs},
        {"layer_interaction": "inter0001"},
    )
    proj = _prod("projection", "proj0001", {"P": (p, "m/m", ("dm_mode", "layer_mode"))}, {})
    h = np.eye(3) - p @ r @ d
    polc = _prod(
        "polc",
        "polc0001",
        {"D_DM": (d, "rad/m", ("slope", "dm_mode")), "H": (h, "1", ("dm_mode", "dm_mode"))},
        {"wfs": wfs, "dms": dms},
        # as the stage builds it: from the stored Mc (R and P are the command matrix's)
        {"interaction": "inter0001", "command_matrix": "cm000001"},
    )
    mc = _prod(
        "command_matrix",
        "cm000001",
        {"Mc": (p @ r, "m/rad", ("dm_mode", "slope"))},
        {"wfs": wfs},
        {"reconstructor": "rec00001", "projection": "proj0001"},
        {"wfs": ["W1", "W2"]},
    )
    tf = _prod(
        "temporal_filters",
        "tf000001",
        {
            "ho/num": (np.array([0.25]), "1", ("z_inverse_power",)),
            "ho/den": (np.array([1.0, -1.0]), "1", ("z_inverse_power",)),
            "ho/delay_frames": (np.array(3.0), "frame", ()),
            "ho/rate_hz": (np.array(500.0), "Hz", ()),
            "ho/gain_ramp": (np.linspace(0, 1, 11), "1", ("frame",)),
        },
        {},
    )
    for prod in (inter, rec, proj, mc, polc, tf):
        st.write(prod)
    return st, {"d": d, "r": r, "p": p, "h": h}


def test_export_writes_speculas_layouts_with_provenance_and_checksums(tiny_store, tmp_path):
    st, m = tiny_store
    out = tmp_path / "out"
    files = export_specula(st, ["inter", "rec0", "proj", "polc", "cm0", "tf0"], out)
    paths = {f.path for f in files}
    assert {
        "im/intmat_inter0001_W1_DM.fits",
        "rec/recmat_rec00001.fits",
        "rec/projmat_proj0001.fits",
        "rec/cmdmat_cm000001.fits",
        "im/polc_intmat_polc0001.fits",
        "rec/polc_hmat_polc0001.fits",
        "rec/polc_recmat_polc0001.fits",
        "rec/polc_projmat_polc0001.fits",
        "filter/iir_tf000001_ho.fits",
    } <= paths
    geo = [WfsSlopes("W1", VALID, 2.0), WfsSlopes("W2", VALID, 4.0)]
    for rel in paths:
        with fits.open(out / rel, checksum=True) as hdul:
            hdul.verify("exception")
            for h in hdul:
                assert "CHECKSUM" in h.header and "DATASUM" in h.header
            hdr = hdul[0].header
            assert hdr["VERSION"] == 1 and hdr["MC_CFGSH"] == "c" * 64
            # every array states its unit in the FITS standard's BUNIT, which astropy
            # parses, and it is the unit the provenance header spells out
            for h in hdul[1:]:
                unit = u.Unit(h.header["BUNIT"], format="fits")
                assert h.header["BUNIT"] == FITS_UNITS[hdr["MC_UNITS"]]
                assert unit.physical_type in ("dimensionless", "length", "wavenumber")
            assert hdr["MC_PROD"] in (
                "interaction",
                "reconstructor",
                "projection",
                "polc",
                "command_matrix",
                "temporal_filters",
            )
    with fits.open(out / "im/polc_intmat_polc0001.fits") as hdul:
        assert len(hdul) == 2 and hdul[1].name == "INTMAT"  # no SLOPEMM/SLOPERMS
        assert np.allclose(hdul[1].data, intmat_to_specula(m["d"], geo), rtol=1e-14, atol=0)
        assert hdul[0].header["MC_KEY"] == "polc0001"
        assert json.loads(hdul[0].header["MC_INPUT"])["command_matrix"] == "cm000001"
    with fits.open(out / "rec/polc_projmat_polc0001.fits") as hdul:  # found through Mc
        assert np.allclose(hdul[1].data, m["p"], rtol=1e-14, atol=0)
    with fits.open(out / "rec/polc_hmat_polc0001.fits") as hdul:
        assert np.array_equal(hdul[1].data, m["h"])
    with fits.open(out / "filter/iir_tf000001_ho.fits") as hdul:
        assert [h.name for h in hdul[1:]] == ["ORDNUM", "ORDDEN", "NUM", "DEN"]
        assert hdul[3].data.shape == (3, 2)  # the HO loop: one filter per DM mode of H/Mc
        assert hdul[0].header["MC_DELAY"] == 3.0  # the plant z^-3 …
        assert hdul[0].header["MC_IIRDL"] == 2.0  # … = IirFilter delay 2 + its DM's :-1
    doc = json.loads((out / "manifest.json").read_text())
    assert {f["path"] for f in doc["files"]} == paths
    assert not [p for p in out.iterdir() if p.name.startswith(".specula-export")]


def test_intmat_bunit_is_per_nm_and_recmat_is_nm(tiny_store, tmp_path):
    st, _ = tiny_store
    out = tmp_path / "out"
    export_specula(st, ["inter", "rec0"], out)
    with fits.open(out / "im/intmat_inter0001_W1_DM.fits") as hdul:
        assert u.Unit(hdul[1].header["BUNIT"], format="fits") == 1 / u.nm
    with fits.open(out / "rec/recmat_rec00001.fits") as hdul:
        assert u.Unit(hdul[1].header["BUNIT"], format="fits") == u.nm


def test_a_units_text_without_a_fits_unit_is_refused():
    with pytest.raises(ValueError, match="no FITS unit"):
        fits_unit("furlongs per fortnight")


def test_failed_export_leaves_nothing(tiny_store, tmp_path):
    st, _ = tiny_store
    bad = _prod(
        "reconstructor",
        "bad00001",
        {"R": (np.zeros((3, 7)), "m/rad", ("layer_mode", "slope"))},
        {"wfs": [{"name": "W1", "kind": "lgs", "fov_arcsec": 2.0}]},
        {"layer_interaction": "inter0001"},
    )
    st.write(bad)
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="7 slope columns"):
        export_specula(st, ["cm0", "bad0"], out)
    assert list(out.iterdir()) == []


def test_unexportable_type_is_refused(tiny_store, tmp_path):
    st, _ = tiny_store
    st.write(
        _prod(
            "ttf_filter", "ttf00001", {"basis": (np.zeros((2, 2)), "1", ("slope", "component"))}, {}
        )
    )
    with pytest.raises(ExportError, match="cannot be exported"):
        export_specula(st, ["ttf0"], tmp_path / "out")


def test_half_fov_is_in_radians():
    assert WfsSlopes("A", VALID, 16.1).half_fov_rad == pytest.approx(8.05 * math.pi / 648000)
