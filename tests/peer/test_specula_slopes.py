"""SPECULA's own Shack-Hartmann chain confirms the slope mapping of the export (peer).

SPECULA 1.1.0's ``SH`` (diffractive spots), ``ShSubapCalibrator`` (its valid
subapertures and their order) and ``ShSlopec`` (centre of gravity) measure known
wavefronts on an annular 4 m pupil, 6×6 lenslets; ours are the geometric slopes of
docs/conventions.md (OPD gradient averaged over the lit part of each valid subaperture,
x then y, row-major) mapped by :func:`slopes_to_specula` (x block then y block,
column-major, units of half the subaperture field of view).

The wavefronts separate every way the mapping could be wrong: an x tilt and a y tilt
(x/y blocks, sign), ``x·y`` (its x slopes vary with y: a row/column-major mix-up
permutes them) and ``x²``. Truth: the two vectors are proportional, correlation ≥ 0.999,
and the factor is the centre-of-gravity gain of a diffractive spot in a finite window
(≈ 0.97 here), within 5 % of 1.

Install: ``make venv-specula``; run: ``make test-specula``.
"""

from __future__ import annotations

import numpy as np
import pytest

specula = pytest.importorskip("specula", reason="specula not installed: make venv-specula")
pytestmark = pytest.mark.peer

specula.init(-1, precision=0)

from specula.data_objects.electric_field import ElectricField  # noqa: E402
from specula.data_objects.pixels import Pixels  # noqa: E402
from specula.processing_objects.sh import SH  # noqa: E402
from specula.processing_objects.sh_slopec import ShSlopec  # noqa: E402
from specula.processing_objects.sh_subap_calibrator import ShSubapCalibrator  # noqa: E402

from morfeo_calib.products.export_specula import ARCSEC, WfsSlopes, slopes_to_specula  # noqa: E402

N_SUB, NPX, PXS, LAM, PP, D = 6, 12, 0.25, 1650.0, 16, 4.0


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    npup = N_SUB * PP
    pitch = D / npup
    yy, xx = (np.mgrid[0:npup, 0:npup] + 0.5) * pitch - D / 2  # row = y, column = x
    r = np.hypot(xx, yy)
    mask = (r <= D / 2) & (r >= 0.15 * D)
    ef = ElectricField(npup, npup, pitch, S0=1, target_device_idx=-1)
    ef.A[:] = mask
    sh = SH(
        wavelengthInNm=LAM,
        subap_wanted_fov=NPX * PXS,
        sensor_pxscale=PXS,
        subap_on_diameter=N_SUB,
        subap_npx=NPX,
        target_device_idx=-1,
    )
    sh.inputs["in_ef"].set(ef)
    ef.generation_time = 1
    sh.setup()
    sh.check_ready(1)
    sh.trigger()
    sh.post_trigger()
    cal = ShSubapCalibrator(
        subap_on_diameter=N_SUB,
        data_dir=str(tmp_path_factory.mktemp("subaps")),
        energy_th=0.5,
        output_tag="subaps",
        target_device_idx=-1,
    )
    cal.inputs["in_i"].set(sh.outputs["out_i"])
    cal.setup()
    cal.check_ready(1)
    cal.trigger()
    cal.post_trigger()
    slopec = ShSlopec(cal.subaps, target_device_idx=-1)
    state = {"t": 1, "setup": False}

    def measure(opd_m):
        state["t"] += 1
        t = state["t"]
        ef.phaseInNm[:] = opd_m * 1e9
        ef.generation_time = t
        sh.check_ready(t)
        sh.trigger()
        sh.post_trigger()
        px = Pixels(*sh.outputs["out_i"].i.shape, target_device_idx=-1)
        px.pixels = sh.outputs["out_i"].i.copy()
        px.generation_time = t
        slopec.inputs["in_pixels"].set(px)
        if not state["setup"]:
            slopec.setup()
            state["setup"] = True
        slopec.check_ready(t)
        slopec.trigger()
        slopec.post_trigger()
        return np.array(slopec.outputs["out_slopes"].slopes)

    lit = mask.reshape(N_SUB, PP, N_SUB, PP).mean(axis=(1, 3))
    valid = lit >= 0.5

    def ours(opd_m):
        gy, gx = np.gradient(opd_m, pitch)
        w = mask.reshape(N_SUB, PP, N_SUB, PP).sum(axis=(1, 3))

        def avg(g):
            return ((g * mask).reshape(N_SUB, PP, N_SUB, PP).sum(axis=(1, 3)) / w)[valid]

        return np.concatenate([avg(gx), avg(gy)])

    return measure, ours, valid, xx, yy


@pytest.mark.parametrize("wavefront", ["x_tilt", "y_tilt", "x_times_y", "x_squared"])
def test_speculas_sh_measures_our_mapped_slopes(chain, wavefront):
    measure, ours, valid, xx, yy = chain
    a = 0.1 * ARCSEC
    opd = {
        "x_tilt": 2 * a * xx,
        "y_tilt": 2 * a * yy,
        "x_times_y": a * xx * yy / (D / 2),
        "x_squared": a * xx**2 / (D / 2),
    }[wavefront]
    spec = measure(opd)
    mapped = slopes_to_specula(ours(opd), [WfsSlopes("W", valid, NPX * PXS)])
    assert spec.shape == mapped.shape == (2 * int(valid.sum()),)
    corr = float(np.corrcoef(spec, mapped)[0, 1])
    gain = float(spec @ mapped / (mapped @ mapped))
    assert corr >= 0.999, corr
    assert abs(gain - 1.0) <= 0.05, gain
