"""LUT update from Ref telemetry (ncpa/update.py): from ≥ 30 simulated observations with
random zero-mean sodium transients, a persistent sodium bias and a known flexure, the
fitted LUT recovers flexure + bias and ignores the transients; an outlier observation
(a lost loop) does not move it; a small update is not issued; bad telemetry is refused."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config.models import NCPA, LGSNCPATerm, NCPAUpdate
from morfeo_calib.ncpa.axes import LUTAxes
from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.model import lgs_coefficients, lgs_table
from morfeo_calib.ncpa.telemetry import Observation, TelemetryError, read_telemetry, write_telemetry
from morfeo_calib.ncpa.update import fit_update

NM = 1e-9
H0 = 90e3
BASIS = tuple(range(5, 13))
TRUTH = NCPA(
    lgs_terms=(
        LGSNCPATerm(noll=5, constant_nm=30.0, elevation_cos_nm=25.0),
        LGSNCPATerm(noll=6, elevation_sin_nm=-15.0, derotation_order=2, derotation_cos_nm=18.0),
        LGSNCPATerm(noll=7, elevation_cos_nm=15.0, derotation_order=1, derotation_sin_nm=10.0),
        LGSNCPATerm(noll=11, constant_nm=6.0, sodium_per_km_nm=1.0),
    ),
    basis_max_noll=12,
)
#: a persistent (non-zero-mean) sodium bias: a static sensing offset the LUT must keep
BIAS = np.zeros(len(BASIS))
BIAS[BASIS.index(11)] = 5 * NM
BIAS[BASIS.index(5)] = -4 * NM
TRANSIENT_RMS = 12 * NM  # per observation sample, spread over the basis
TRANSIENT_TAU_S = 120.0
SETTINGS = NCPAUpdate(
    converged_after_s=30.0, min_observations=5, outlier_sigma=5.0, min_change_nm=2.0
)
DM_MODES = {"M4": 24, "DM2": 6}


def _axes():
    return LUTAxes(
        np.array([30.0, 50.0, 70.0, 90.0]), np.arange(8) * 45.0, np.array([85e3, 95e3]), 2.0, 2000.0
    )


def _modal_images():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.standard_normal((24, len(BASIS))))
    return np.vstack([q, np.zeros((6, len(BASIS)))])


def _lut(scale: float) -> NCPALut:
    """The parent: the design model, ``scale`` × the true flexure (no bias)."""
    ax = _axes()
    table = scale * lgs_table(TRUTH, BASIS, ax, H0)
    return NCPALut(
        ax,
        BASIS,
        table,
        _modal_images(),
        {"W": np.ones((4, len(BASIS)))},
        dm_modes=DM_MODES,
        key="parent0",
        root_key="parent0",
    )


def _truth(e, r, h):
    return lgs_coefficients(TRUTH, BASIS, e, r, h, H0) + BIAS


def _observation(rng, name) -> Observation:
    n, dt = 360, 20.0
    t = np.arange(n) * dt
    e0 = rng.uniform(35.0, 85.0)
    el = np.clip(e0 + rng.choice([-1, 1]) * 25.0 * t / t[-1], 31.0, 89.0)
    rot = (rng.uniform(0, 360) + 60.0 * t / t[-1]) % 360
    h = np.full(n, rng.uniform(86e3, 94e3))
    a = np.exp(-dt / TRANSIENT_TAU_S)
    x = np.zeros((n, len(BASIS)))
    x[0] = rng.standard_normal(len(BASIS))
    for k in range(1, n):
        x[k] = a * x[k - 1] + np.sqrt(1 - a * a) * rng.standard_normal(len(BASIS))
    trans = x * TRANSIENT_RMS / np.sqrt(len(BASIS))
    c = np.array([_truth(*v) for v in zip(el, rot, h, strict=True)]) + trans
    r = c @ _modal_images().T + 0.5 * NM * rng.standard_normal((n, 30))
    return Observation(name, t, r, el, rot, h, np.ones(n, bool), DM_MODES)


@pytest.fixture(scope="module")
def observations():
    rng = np.random.default_rng(7)
    return [_observation(rng, f"obs{i}") for i in range(80)]


def _errors(lut, counts):
    nodes = lut.axes.nodes()
    err, ref = [], []
    for idx in zip(*np.nonzero(counts), strict=True):
        truth = _truth(*nodes[idx])
        err.append(np.linalg.norm(lut.coefficients[idx] - truth))
        ref.append(np.linalg.norm(truth))
    return np.sqrt(np.mean(np.square(err))), np.sqrt(np.mean(np.square(ref)))


def test_update_recovers_flexure_and_bias_and_ignores_transients(observations):
    parent = _lut(0.7)
    out = fit_update(parent, observations, SETTINGS)
    assert out.issued and out.lut.version == 2 and out.lut.root_key == "parent0"
    assert out.updated_cells >= 10, out.updated_cells
    err, ref = _errors(out.lut, out.counts)
    err_parent, _ = _errors(parent, out.counts)
    # measured: 2.7 nm RMS for 44 nm RMS of flexure + bias (parent: 12 nm), 7 of 160
    # clean visits rejected
    assert err <= 0.10 * ref, (err, ref)
    assert err < 0.25 * TRANSIENT_RMS  # the transients average out
    assert err_parent > 0.2 * ref  # the parent really was wrong
    # the persistent bias is kept: the mean residual along BIAS is ≈ BIAS
    nodes = out.lut.axes.nodes()
    cells = list(zip(*np.nonzero(out.counts), strict=True))
    kept = np.mean(
        [out.lut.coefficients[i] - lgs_coefficients(TRUTH, BASIS, *nodes[i], H0) for i in cells],
        axis=0,
    )
    assert np.dot(kept, BIAS) / np.dot(BIAS, BIAS) == pytest.approx(1.0, abs=0.15)
    # clean observations are rarely rejected (the tails of the within-cell spread)
    visits = int(np.sum(out.counts)) + len(out.rejected)
    assert len(out.rejected) <= 0.1 * visits, (len(out.rejected), visits)


def test_an_outlier_observation_does_not_move_the_lut(observations):
    parent = _lut(0.7)
    o = observations[0]  # the same track, but the Ref loop never closed: offsets at zero
    lost = Observation(
        "lost",
        o.time_s,
        0 * o.modal_offsets,
        o.elevation_deg,
        o.derotation_deg,
        o.sodium_altitude_m,
        o.converged,
        DM_MODES,
    )
    clean = fit_update(parent, observations, SETTINGS)
    dirty = fit_update(parent, observations + [lost], SETTINGS)
    lost_cells = {tuple(r["cell"]) for r in dirty.rejected if r["observation"] == "lost"}
    visited = {n for n in np.ndindex(*parent.axes.shape) if clean.counts[n] > 0}
    assert lost_cells and lost_cells <= visited  # rejected in every updated cell it visited
    # measured: 0 (the lost loop changes no other verdict); without rejection: 10.5 nm
    moved = np.max(np.abs(dirty.lut.coefficients - clean.lut.coefficients))
    assert moved < 0.5 * NM, moved
    # without the rejection the lost loop would pull its cells by ~1/(n+1) of the flexure
    loose = fit_update(
        parent, observations + [lost], SETTINGS.model_copy(update={"outlier_sigma": 1e3})
    )
    assert np.max(np.abs(loose.lut.coefficients - clean.lut.coefficients)) > 3 * NM


def test_a_small_update_is_not_issued(observations):
    """A parent that is already right (flexure + bias): the telemetry moves its cells by the
    averaged transients only, below a 10 nm threshold — no update; a 1 nm one issues."""
    ax = _axes()
    right = lgs_table(TRUTH, BASIS, ax, H0) + BIAS
    parent = NCPALut(
        ax,
        BASIS,
        right,
        _modal_images(),
        {"W": np.ones((4, len(BASIS)))},
        dm_modes=DM_MODES,
        key="p",
        root_key="p",
    )
    out = fit_update(parent, observations, SETTINGS.model_copy(update={"min_change_nm": 10.0}))
    assert not out.issued and "below ncpa.update.min_change_nm 10" in out.reason
    assert 0 < out.max_change_m < 10 * NM
    low = SETTINGS.model_copy(update={"min_change_nm": 0.9 * out.max_change_m / NM})
    assert fit_update(parent, observations, low).issued


def test_too_few_observations_leave_the_parent(observations):
    out = fit_update(_lut(0.7), observations[:2], SETTINGS)
    assert not out.issued and "min_observations" in out.reason


def test_telemetry_round_trip_and_refusals(tmp_path, observations):
    o = observations[0]
    p = write_telemetry(tmp_path / "o.h5", o)
    back = read_telemetry(p)
    assert np.array_equal(back.modal_offsets, o.modal_offsets) and back.dm_modes == DM_MODES
    bad = o.modal_offsets.copy()
    bad[3, 2] = np.nan
    with pytest.raises(TelemetryError, match="non-finite"):
        Observation(
            "nan",
            o.time_s,
            bad,
            o.elevation_deg,
            o.derotation_deg,
            o.sodium_altitude_m,
            o.converged,
            DM_MODES,
        )
    with pytest.raises(TelemetryError, match="modal_offsets must be"):
        Observation(
            "shape",
            o.time_s,
            o.modal_offsets[:-1],
            o.elevation_deg,
            o.derotation_deg,
            o.sodium_altitude_m,
            o.converged,
            DM_MODES,
        )
    short = Observation(
        "modes",
        o.time_s,
        o.modal_offsets[:, :20],
        o.elevation_deg,
        o.derotation_deg,
        o.sodium_altitude_m,
        o.converged,
        {"M4": 20},
    )
    with pytest.raises(TelemetryError, match="20 modal offsets"):
        fit_update(_lut(0.7), [short], SETTINGS)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["o.h5"]


def test_offsets_are_read_with_the_observations_modal_images(observations):
    """Telemetry of a loop whose modal deformation of a Zernike is ``M2`` (e.g. ``Mc·G``
    at its elevation), not the pupil-DM fit: read with ``M2`` it gives the same fit as the
    original; read with the pupil-DM fit it would be biased."""
    parent = _lut(0.7)
    m = _modal_images()
    rng = np.random.default_rng(3)
    m2 = m @ (np.eye(len(BASIS)) + 0.3 * rng.standard_normal((len(BASIS), len(BASIS))))
    m2[24:] = 0.05 * rng.standard_normal((6, len(BASIS)))  # the altitude DMs take a part
    moved = [
        Observation(
            o.name,
            o.time_s,
            (o.modal_offsets @ np.linalg.pinv(m).T) @ m2.T,
            o.elevation_deg,
            o.derotation_deg,
            o.sodium_altitude_m,
            o.converged,
            DM_MODES,
        )
        for o in observations[:40]
    ]
    ref = fit_update(parent, observations[:40], SETTINGS)
    good = fit_update(parent, moved, SETTINGS, images=[m2] * len(moved))
    np.testing.assert_allclose(good.lut.coefficients, ref.lut.coefficients, atol=1e-13)
    bad = fit_update(parent, moved, SETTINGS)
    assert np.max(np.abs(bad.lut.coefficients - ref.lut.coefficients)) > 3 * NM
