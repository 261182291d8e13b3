"""Round trip of the SPECULA export through SPECULA 1.1.0's own classes (test-only peer).

SPECULA pins an older SynIM than the ``peer`` extra, so it lives in its own environment:
``make venv-specula`` (creates ``.venv-specula`` with specula 1.1.0 and this project
without the ``peer`` extra), then ``make test-specula``. In the main ``.venv`` these tests
skip (specula is not importable).

What is checked, on the mini products of the validation gate (elevation 60°):

* every exported file restores with SPECULA's ``Intmat.restore``, ``Recmat.restore`` and
  ``IirFilterData.restore`` and holds our values in SPECULA's order and units
  (:mod:`morfeo_calib.products.export_specula`);
* SPECULA's ``ModalrecImplicitPolc`` built from the exported POLC trio (R, Π·P, D_DM)
  computes our ``H = I − Π P R D_DM``;
* SPECULA's ``ModalrecImplicitPolc`` fed our ``C`` (= ``Mc``) and ``H``, followed by
  SPECULA's ``IirFilter`` with the exported HO filter, gives, frame after frame, the
  runner's residual ``e = −Mc s − H m`` and command (:class:`LinearController`) for the
  same slopes and applied commands, to 1e-6 relative (in SPECULA's units: ``−1e9`` times
  ours, nm).
"""

from __future__ import annotations

import numpy as np
import pytest

specula = pytest.importorskip("specula", reason="specula not installed: make venv-specula")
pytestmark = pytest.mark.peer

specula.init(-1, precision=0)  # CPU, float64

from specula.base_value import BaseValue  # noqa: E402
from specula.data_objects.iir_filter_data import IirFilterData  # noqa: E402
from specula.data_objects.intmat import Intmat  # noqa: E402
from specula.data_objects.recmat import Recmat  # noqa: E402
from specula.data_objects.slopes import Slopes  # noqa: E402
from specula.processing_objects.iir_filter import IirFilter  # noqa: E402
from specula.processing_objects.modalrec_implicit_polc import (  # noqa: E402
    ModalrecImplicitPolc,
)

from morfeo_calib.products.export_specula import (  # noqa: E402
    export_specula,
    iir_to_specula,
    intmat_to_specula,
    recmat_to_specula,
    slope_geometry,
    slopes_to_specula,
)
from morfeo_calib.runner.loop import LinearController  # noqa: E402

CPU = -1


@pytest.fixture(scope="module")
def exported(gate_store, tmp_path_factory):
    st = gate_store
    keys = {}
    for t in ("interaction", "command_matrix", "polc", "temporal_filters", "projection"):
        e = [x for x in st.entries(t) if "lgs_validity" not in x.conditions]
        keys[t] = e[0].key
    # R is an input of the command matrix (polc is built from the stored Mc)
    rec_key = st.read(keys["command_matrix"]).inputs["reconstructor"]
    keys["reconstructor"] = rec_key
    out = tmp_path_factory.mktemp("specula_export")
    files = export_specula(st, list(keys.values()), out)
    return st, keys, out, {f.path: f for f in files}


def test_every_file_restores_with_our_values(exported):
    st, keys, out, files = exported
    prods = {t: st.read(k) for t, k in keys.items()}
    n_checked = 0
    for rel, f in files.items():
        path = str(out / rel)
        p = prods[f.product]
        if f.specula_class == "Intmat":
            got = np.asarray(Intmat.restore(path, target_device_idx=CPU).intmat)
            if f.product == "interaction":
                w, plane = rel.removesuffix(".fits").split("_")[-2:]
                ds = p.datasets[f"dm/{w}/{plane}/modal"].data
                geo = [g for g in _geo_of(st, p) if g.name == w]
            else:
                ds = p.datasets["D_DM"].data
                geo = slope_geometry(st, p, ds.shape[0])
            want = intmat_to_specula(ds, geo)
        elif f.specula_class == "Recmat":
            got = np.asarray(Recmat.restore(path, target_device_idx=CPU).recmat)
            want = _recmat_truth(st, p, rel)
        else:
            filt = IirFilterData.restore(path, target_device_idx=CPU)
            loop = rel.removesuffix(".fits").split("_", 2)[2]
            n = filt.num.shape[0]
            _, _, num, den = iir_to_specula(
                p.datasets[f"{loop}/num"].data, p.datasets[f"{loop}/den"].data, n
            )
            np.testing.assert_array_equal(np.asarray(filt.den), den)
            got, want = np.asarray(filt.num), num
        assert got.shape == want.shape, rel
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=0, err_msg=rel)
        n_checked += 1
    assert n_checked == len(files) >= 10


def _geo_of(st, p):
    from morfeo_calib.products.export_specula import WfsSlopes

    specs = {w["name"]: w for w in p.config_slice["wfs"]}
    return [
        WfsSlopes(n.split("/")[1], np.asarray(d.data, bool), specs[n.split("/")[1]]["fov_arcsec"])
        for n, d in p.datasets.items()
        if n.startswith("wfs/") and n.endswith("/valid")
    ]


def _recmat_truth(st, p, rel):
    if rel.startswith("rec/projmat_") or rel.startswith("rec/polc_hmat_"):
        return p.datasets["P" if p.product == "projection" else "H"].data
    if rel.startswith("rec/cmdmat_"):
        mc = p.datasets["Mc"].data
        return recmat_to_specula(mc, slope_geometry(st, p, mc.shape[1]))
    if rel.startswith("rec/recmat_"):
        r = p.datasets["R"].data
        return recmat_to_specula(r, slope_geometry(st, p, r.shape[1]))
    behind = st.read(p.inputs["command_matrix"]).inputs if p.product == "polc" else {}
    if rel.startswith("rec/polc_recmat_"):  # polc is built from Mc: R, P, Π are Mc's inputs
        r = st.read(behind["reconstructor"]).datasets["R"].data
        return recmat_to_specula(r, slope_geometry(st, p, r.shape[1]))
    if rel.startswith("rec/polc_projmat_"):
        pp = st.read(behind["projection"]).datasets["P"].data
        pi = st.read(behind["virtual_to_physical"])
        from morfeo_calib.products.export_specula import _pi_blockdiag

        return _pi_blockdiag(pi, p) @ pp
    raise AssertionError(rel)


def test_speculas_implicit_polc_computes_the_seeds_h(exported):
    """From R, Π·P and D_DM SPECULA forms C = Π P R and H = I − C D_DM: the seed's H, with
    no F_TTF (SPECULA filters slopes in its slope computers) — checked against our stored
    Π P R (``PiPR``). Our polc product's H = I − Mc D_DM has F_TTF in Mc: it differs by
    Π P R (I − F_TTF) D_DM, so driving SPECULA with our H takes the Mc route (below)."""
    st, keys, out, _ = exported
    tag = keys["polc"][:12]
    rec = ModalrecImplicitPolc(
        recmat=Recmat.restore(str(out / f"rec/polc_recmat_{tag}.fits"), target_device_idx=CPU),
        projmat=Recmat.restore(str(out / f"rec/polc_projmat_{tag}.fits"), target_device_idx=CPU),
        intmat=Intmat.restore(str(out / f"im/polc_intmat_{tag}.fits"), target_device_idx=CPU),
        target_device_idx=CPU,
    )
    polc, cm = st.read(keys["polc"]), st.read(keys["command_matrix"])
    d = np.asarray(polc.datasets["D_DM"].data, dtype=float)
    pipr = np.asarray(cm.datasets["PiPR"].data, dtype=float)
    seed_h = np.eye(d.shape[1]) - pipr @ d
    got = np.asarray(rec.h_mat.recmat)
    np.testing.assert_allclose(got, seed_h, rtol=0, atol=1e-9)
    ttf_part = np.asarray(polc.datasets["H"].data) - seed_h  # Π P R (I − F_TTF) D_DM
    mc = np.asarray(cm.datasets["Mc"].data, dtype=float)
    np.testing.assert_allclose(ttf_part, (pipr - mc) @ d, rtol=0, atol=1e-9)


def test_speculas_polc_and_iir_give_the_runners_command(exported):
    st, keys, out, _ = exported
    cm, polc, tf = (st.read(keys[t]) for t in ("command_matrix", "polc", "temporal_filters"))
    mc = np.asarray(cm.datasets["Mc"].data)
    h = np.asarray(polc.datasets["H"].data)
    n_modes, n_slopes = mc.shape
    geo = slope_geometry(st, cm, n_slopes)
    ctag, ptag, ftag = keys["command_matrix"][:12], keys["polc"][:12], keys["temporal_filters"][:12]

    # SPECULA: C = Mc (recmat) with an identity projection, our H in place of I - C D
    c_mat = Recmat.restore(str(out / f"rec/cmdmat_{ctag}.fits"), target_device_idx=CPU)
    rec = ModalrecImplicitPolc(
        recmat=c_mat,
        projmat=Recmat(np.eye(n_modes), target_device_idx=CPU),
        intmat=Intmat.restore(str(out / f"im/polc_intmat_{ptag}.fits"), target_device_idx=CPU),
        target_device_idx=CPU,
    )
    rec.h_mat = Recmat.restore(str(out / f"rec/polc_hmat_{ptag}.fits"), target_device_idx=CPU)
    slopes = Slopes(slopes=np.zeros(n_slopes), target_device_idx=CPU)
    commands = BaseValue(value=np.zeros(n_modes), target_device_idx=CPU)
    rec.inputs["in_slopes"].set(slopes)
    rec.inputs["in_commands"].set(commands)
    slopes.generation_time = commands.generation_time = 0
    rec.setup()
    iir = IirFilter(
        IirFilterData.restore(str(out / f"filter/iir_{ftag}_ho.fits"), target_device_idx=CPU),
        target_device_idx=CPU,
    )
    iir.inputs["delta_comm"].set(rec.modes)
    rec.modes.generation_time = 0
    iir.setup()

    # the runner: e = -Mc s - H m (runner/loop.py), its controller without the gain ramp
    ho = LinearController(tf.datasets["ho/num"].data, tf.datasets["ho/den"].data, n_modes)
    rng = np.random.default_rng(16)
    err_e = err_m = 0.0
    scale_e = scale_m = 0.0
    for k in range(1, 13):
        s = rng.standard_normal(n_slopes) * 2e-7  # rad
        m_applied = rng.standard_normal(n_modes) * 5e-8  # m RMS per DM mode
        e = -(mc @ s) - h @ m_applied
        m = ho.step(e)

        t = k * 1000
        slopes.slopes[:] = slopes_to_specula(s, geo)
        commands.value[:] = -1e9 * m_applied
        slopes.generation_time = commands.generation_time = t
        # SPECULA's own step sequence (LoopControl): check_ready, trigger, post_trigger
        assert rec.check_ready(t)
        rec.trigger()
        rec.post_trigger()
        modes = np.array(rec.modes.value)
        assert iir.check_ready(t)
        iir.trigger()
        iir.post_trigger()
        comm = np.array(iir.out_comm_no_delay.value)

        err_e = max(err_e, float(np.max(np.abs(modes / -1e9 - e))))
        err_m = max(err_m, float(np.max(np.abs(comm / -1e9 - m))))
        scale_e = max(scale_e, float(np.max(np.abs(e))))
        scale_m = max(scale_m, float(np.max(np.abs(m))))
    assert scale_e > 0 and scale_m > 0
    assert err_e <= 1e-6 * scale_e, (err_e, scale_e)
    assert err_m <= 1e-6 * scale_m, (err_m, scale_m)
