"""The science penalty of running on a schedule node's products instead of the exact ones.

Between two HO nodes the telescope runs on the nearest node's products while its geometry
(post-focal DM rotation, LGS footprint, airmass) is that of the true elevation. The
penalty of the node is the *wavefront the node's products add* to the science residual:
both product sets are run in closed loop on one runner model at the true geometry (the
gate's loop: :func:`~morfeo_calib.runner.gate.validate_products`' plant, steps, settling
and LGS-only disturbances), on the same screens and the same noise draws (the model's
noise sequence restarted, the disturbances drawn again from the same seed). The screens
are functions of time alone, so the two science residuals differ at every sample by
exactly the DM shape of the difference of the two runs' actuator commands, ``δ(t, θ)``;
the penalty is its RMS over the science samples and the in-field directions (piston
removed, as the gate's WFE):

    penalty² = ⟨‖δ(t, θ)‖²⟩_{t, θ ∈ field}.

Why this and not the difference of the two runs' residuals. The residual of a run on the
exact products is ~500 nm on mini (fitting, tomography, temporal error); a 10 nm added
error changes it by ``500 − √(500² − 10²)`` = 0.1 nm. The plain difference ``σ_node −
σ_exact`` is therefore dominated by anything else the node's products change (a node at
another elevation also assumes another airmass, so other turbulence priors and noise
weights, which can *lower* the residual by a few nm), and the quadrature difference
``√(σ_node² − σ_exact²)`` — the right definition of an added error only when the added
error is uncorrelated with the rest — is not defined when it does. The paired ``δ`` is
the added error itself, whatever its correlation with the exact residual; by the triangle
inequality ``|σ_node − σ_exact| ≤ penalty``, so a node within the budget by this measure
is within it by the others. Both are reported (:class:`NodePenalty`).

Units: nm (RMS over the science pupil samples, piston removed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.runner.gate import GateThresholds, config_plant
from morfeo_calib.runner.lgs_disturbances import LGSDisturbance
from morfeo_calib.runner.loop import LoopProducts, LoopResult, run_loop
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

NM = 1e-9


@dataclass(frozen=True)
class NodePenalty:
    """Paired closed-loop comparison of a node's products with the exact node's [nm]."""

    penalty_nm: float  # RMS of the added residual δ (module docstring)
    exact_wfe_nm: float  # field RMS residual on the exact products
    node_wfe_nm: float  # field RMS residual on the node's products
    samples: int  # science samples compared

    @property
    def quadrature_nm(self) -> float:
        """``√(σ_node² − σ_exact²)``, 0 when the node's residual is the lower."""
        return math.sqrt(max(0.0, self.node_wfe_nm**2 - self.exact_wfe_nm**2))


def _run(pm: PhysicalModel, cfg: SystemConfig, products: LoopProducts, seed: int, th):
    """One gate loop on ``pm`` from the start of its noise sequence; the actuator strokes
    acting at each science sample."""
    v = cfg.validation
    pm.reset_noise()
    pm.set_sodium_altitude_error(0.0)
    dist = LGSDisturbance(pm, th.steps, jitter_rms_arcsec=v.lgs_jitter_rms_arcsec,
                          sodium_differential_m=v.sodium_differential_m, seed=seed)  # fmt: skip
    samples: list[tuple[float, np.ndarray]] = []

    def record(k: int, t: float, commands: np.ndarray) -> None:
        samples.append((t, np.array(commands, copy=True)))

    res = run_loop(
        pm,
        products,
        th.steps,
        settle_frames=th.settle_frames,
        lgs_disturbance=dist,
        on_science=record,
    )
    return res, samples


def node_penalties(
    cfg: SystemConfig,
    exact: LoopProducts,
    nodes: Mapping[str, LoopProducts],
    *,
    elevation_deg: float,
    seed: int = 0,
    options: RunnerOptions | None = None,
    thresholds: GateThresholds | None = None,
) -> tuple[dict[str, NodePenalty], LoopResult, dict[str, LoopResult]]:
    """Run ``exact`` and each of ``nodes`` in the gate's closed loop at the true
    ``elevation_deg`` on one model (``options``: the runner's, e.g. the true PFDM rotation
    as its DM mis-registration); the penalty of each node (module docstring), the exact
    run's result and each node's."""
    th = thresholds or GateThresholds.from_config(cfg)
    exact = config_plant(cfg, exact)
    base = options or RunnerOptions(oversampling=int(cfg.validation.oversampling))
    opt = replace(base, duration_s=max(base.duration_s, th.steps / exact.ho.rate_hz))
    pm = PhysicalModel(
        cfg, zenith_angle_deg=zenith_from_elevation(elevation_deg), seed=seed, options=opt
    )
    res_e, s_e = _run(pm, cfg, exact, seed, th)
    no_atmosphere = [np.zeros_like(w) for w in pm.layer_opd(0.0)]
    field = pm.directions.in_field
    exact_wfe = res_e.field_mean(res_e.wfe_nm)
    penalties, results = {}, {}
    for name, products in nodes.items():
        res_n, s_n = _run(pm, cfg, config_plant(cfg, products), seed, th)
        results[name] = res_n
        if res_e.diverged or res_n.diverged or len(s_e) != len(s_n) or not s_e:
            penalties[name] = NodePenalty(math.inf, exact_wfe, math.inf, 0)
            continue
        acc = 0.0
        for (t, c_e), (t_n, c_n) in zip(s_e, s_n, strict=True):
            if t != t_n:
                raise RuntimeError("the paired runs sampled the science at different times")
            d = pm.science_pupil.evaluate(pm.science_opd(t, c_n - c_e, no_atmosphere))
            acc += float(np.mean(d.wfe_m[field] ** 2))
        penalties[name] = NodePenalty(
            math.sqrt(acc / len(s_e)) / NM, exact_wfe, res_n.field_mean(res_n.wfe_nm), len(s_e)
        )
    return penalties, res_e, results
