"""The gate's paired reference: a reconstructor of the runner's own, closed on the same
screens as the products under test.

The gate closes :func:`mmse_reference_products` (the runner's own MMSE,
:mod:`~morfeo_calib.runner.mmse_reference`); the regularised least-squares reference
below (:func:`reference_products`, the first one: its ±10 % realisation spread against
the products hid 10 % degradations) is kept for comparison and its tests.

What the gate compares the products' closed-loop figures with (ratio thresholds in
:class:`~morfeo_calib.runner.gate.GateThresholds`): no pipeline code and no product
enters it but the NGS loops', which both runs share (so that their ratio is the HO
chain's alone).

* **Measurement**: the runner's push-pull (:func:`~morfeo_calib.runner.calibration.push_pull`,
  noise-free) of every actuator of every DM on every LGS WFS — a zonal interaction
  ``D`` [rad per m of stroke] of its own DM and SH models, with the DMs' true placement.
* **Split tomography**: each LGS WFS's tip, tilt and focus are projected out with the
  runner's own slope signatures
  (:func:`~morfeo_calib.runner.algebraic_checks.runner_ttf_signatures`): ``D̃ = F D``.
* **Reconstructor**: regularised least squares on the actuators,
  ``M = (D̃ᵀ D̃ + α I)⁻¹ D̃ᵀ`` with ``α = tikhonov · λ_max(D̃ᵀ D̃)``; it minimises the
  LGS-averaged residual, not the science field's (a generalised-LS MCAO), and is blind to
  the TT/focus signatures by construction (``D̃ᵀ U = 0``).
* **Loop**: POLC with ``H = I − M D``, the configuration's HO controller (integrator
  ``g/(1 − z⁻¹)``, the configured closure ramp), rate and delay; the DMs driven zonally
  (``M2C = I``); the products' LO loop; no Ref loop (its 17 s time constant is invisible
  in a gate run).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from morfeo_calib.config.models import Integrator, SystemConfig
from morfeo_calib.runner.algebraic_checks import runner_ttf_signatures
from morfeo_calib.runner.calibration import push_pull
from morfeo_calib.runner.loop import ControllerSpec, LoopProducts
from morfeo_calib.runner.physical_model import PhysicalModel

#: Default Tikhonov weight of the reference, relative to the largest eigenvalue.
TIKHONOV = 1e-3


def measured_interaction(pm: PhysicalModel) -> np.ndarray:
    """Zonal ``D`` (LGS slopes stacked in config order, actuators of all DMs) [rad/m]."""
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    rows = []
    for w in lgs:
        blocks = []
        for d in pm.dms:
            m, _ = push_pull(pm, w, d.name, np.eye(d.n_actuators), noise=False)
            blocks.append(m)
        rows.append(np.hstack(blocks))
    return np.vstack(rows)


def reference_reconstructor(
    pm: PhysicalModel, d: np.ndarray, tikhonov: float = TIKHONOV, *, overwrite: bool = False
):
    """``M = (D̃ᵀ D̃ + α I)⁻¹ D̃ᵀ`` (module docstring) for the zonal ``d``; ``overwrite``
    filters ``d`` in place (``d`` becomes ``D̃``: 2 GB saved at full scale)."""
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    rows = np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in lgs]
    )
    u = np.hstack([np.linalg.qr(runner_ttf_signatures(pm, w)[rows])[0] for w in lgs])
    u = np.linalg.qr(u)[0]  # the blocks are disjoint: already orthonormal, kept exact
    df = d if overwrite else d.copy()
    df -= u @ (u.T @ df)
    n = df.T @ df
    alpha = tikhonov * float(np.linalg.eigvalsh(n)[-1])
    return np.linalg.solve(n + alpha * np.eye(n.shape[0]), df.T)


def config_controller(cfg: SystemConfig) -> ControllerSpec:
    """The configuration's HO controller as the loop runs it (integrators and IIRs), with
    the designed closure ramp."""
    loop = cfg.loops.ho
    c = loop.controller
    if isinstance(c, Integrator):
        num, den = np.array([c.gain]), np.array([1.0, -c.leak])
    else:
        n_extra = len(c.poles) - len(c.zeros)
        num = c.gain * np.concatenate([np.zeros(n_extra), np.atleast_1d(np.poly(c.zeros))])
        den = np.atleast_1d(np.poly(c.poles))
    # the closure ramp the products' temporal_filters carry (control.ramp.design_ramp)
    from morfeo_calib.control.ramp import design_ramp
    from morfeo_calib.control.transfer import TransferFunction

    tf = TransferFunction(np.real(num).astype(float), np.real(den).astype(float))
    ramp = design_ramp(tf, float(loop.delay_frames), loop.closure_ramp_frames).ramp
    return ControllerSpec(
        num=np.real(num).astype(float),
        den=np.real(den).astype(float),
        delay_frames=float(loop.delay_frames),
        gain_ramp=ramp,
        rate_hz=float(loop.rate_hz),
    )


def reference_products(
    cfg: SystemConfig, pm: PhysicalModel, products: LoopProducts, tikhonov: float = TIKHONOV
) -> LoopProducts:
    """The runner's own HO loop (module docstring), sharing ``products``' LO loop."""
    d = measured_interaction(pm)
    m = reference_reconstructor(pm, d, tikhonov, overwrite=True)
    # d is now D̃ = F D; M F = M (M is blind to the signatures), so M D̃ = M D
    zonal = {dm.name: np.eye(dm.n_actuators) for dm in pm.dms}
    return replace(
        products,
        mc=m,
        m2c=zonal,
        ho=config_controller(cfg),
        law="polc",
        h=np.eye(m.shape[0]) - m @ d,
        d_dm=d,
        truth=None,
        keys={"reference": "runner"},
    )


def mmse_reference_products(
    cfg: SystemConfig,
    pm: PhysicalModel,
    products: LoopProducts,
    statistics=None,
    reconstructor: np.ndarray | None = None,
    interaction: np.ndarray | None = None,
) -> LoopProducts:
    """The gate's paired reference since issue 18's second round: the runner's own MMSE
    (:mod:`~morfeo_calib.runner.mmse_reference`: its layers, Cn², von Kármán covariance,
    SH and noise models, DMs at their true placement), optimal among reconstructors that
    drive the DMs through the products' modes (``modal_basis``' M2C, whose own span is
    checked by the per-mode interaction checks), blind to each LGS's tip/tilt/focus; POLC
    with ``H = I − R* D M`` (``D`` the runner's push-pull, :func:`measured_interaction`),
    the configuration's HO controller, the products' LO loop, no Ref loop.

    ``statistics``: the model's :class:`~morfeo_calib.runner.mmse_reference.
    RunnerStatistics` when already computed, ``reconstructor`` its modal ``R*`` (the
    gate's model check computes both); ``interaction`` the runner's zonal push-pull
    :func:`measured_interaction` when already measured (the degraded patterns' runs share
    one, measured with every WFS on)."""
    from morfeo_calib.runner.mmse_reference import mmse_reconstructor, runner_statistics

    b = products.m2c_blockdiag()
    r = reconstructor
    if r is None:
        st = runner_statistics(pm) if statistics is None else statistics
        r = mmse_reconstructor(st, b)
    d = (measured_interaction(pm) if interaction is None else interaction) @ b
    return replace(
        products,
        mc=r,
        ho=config_controller(cfg),
        law="polc",
        h=np.eye(r.shape[0]) - r @ d,
        d_dm=d,
        truth=None,
        keys={"reference": "runner_mmse"},
    )
