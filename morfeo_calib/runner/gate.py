"""The validation gate: the products of a store in closed loop on the runner.

:func:`validate` looks the HO loop's products up in the store (``command_matrix`` and,
for the POLC law, ``polc`` at the requested elevation; ``modal_basis``;
``temporal_filters``), runs :func:`~morfeo_calib.runner.loop.run_loop` on an independent
:class:`~morfeo_calib.runner.physical_model.PhysicalModel` at that elevation, and checks
the outcome against :class:`GateThresholds`. The report (:class:`GateReport`) is
JSON-able and names every check with its value, threshold and verdict.

Thresholds (defaults of :class:`GateThresholds`) were set from :func:`validate` runs of
the correct mini products (``data/configs/mini.yaml`` built by the pipeline, elevation
60°, 400 frames at 500 Hz, 200 frames of settling, POLC law, ``temporal_filters`` as
built, noise on) on seeds 0–7:

=================================  ==============================  ============
check                              correct products, seeds 0–7     threshold
=================================  ==============================  ============
field residual / open loop (TT     0.471 – 0.578                   ≤ 0.85
removed, RMS over the 60″ field)
min field K Strehl (TT removed)    0.069 – 0.350                   ≥ 0.02
command growth (last/first         0.84 – 1.09                     ≤ 2.0
quarter of the averaging window)
residual growth (same)             0.77 – 0.93                     ≤ 2.0
loop stable (no stroke beyond      all 400 frames                  all frames
100 µm, no non-finite command)
=================================  ==============================  ============

(The per-seed spread of the residual ratio is the realisation spread of a 0.4 s
averaging window.) These figures were first taken while the ``temporal_filters`` product
stored the HO gain squared (0.0625); after the fix, at the configured 0.25, seeds 0–3 give
residual ratios 0.44 – 0.57, Strehl minima 0.26 – 0.37, command growth 0.91 – 1.07 and
residual growth 0.76 – 0.90: the thresholds keep their margins. With the NGS loops of the
products on (a store that also holds ``lo_reconstructor``, ``ref_reconstructor``,
``multirate_lut``, ``projection``: the LO loop with the look-up tables replaces the
runner's own tip-tilt loop and the Ref loop runs; :func:`~morfeo_calib.runner.loop.run_loop`),
seeds 0–3 give residual ratios 0.43 – 0.49, Strehl minima 0.26 – 0.42, command growth
0.90 – 1.04 and residual growth 0.94 – 1.07 (the LO loop corrects focus and plate scale,
which the TT-removed residual keeps); a store without those products runs the HO loop with
the runner's tip-tilt loop, as before.

With the same settings the gate fails, by divergence within about 250 frames, a
sign-flipped ``Mc``, ``Mc`` with the x and y halves of every WFS swapped, ``Mc`` with two
LGS WFS blocks swapped, and an HO gain 3× the configured one (re-checked with the LO
and Ref loops closed from the products: every mutation still fails, the correct products
still pass; tests/integration/test_gate_mutations.py). The closed-loop figures
alone do *not* separate products of the wrong elevation node (30° products used at 60°:
residual ratio +5.5 – 10.4 % on the same seed, inside the seed spread) nor a true
half-pitch (0.4 m) M4 shift (+0 – 18 %, runner tip-tilt loop); the per-DM interaction
check does (see :class:`GateThresholds`: 0.093 / 0.163 on DM2 / DM1 for the wrong node,
0.80 on M4 for the stale mis-registration, against ≤ 0.0045 for correct products). With the
LO and Ref loops of the products closed, the half-pitch M4 shift also fails the
closed-loop checks (``make run``'s settings, seed 0: residual ratio 5.6, command growth
8.1, dm_interaction_M4 0.79 before the check's extrapolation to zero pixel size); after
``misreg estimate --from-runner`` and a rebuild: 0.50, 0.96 and 0.035 (the same), a pass.

Since issue 18 (a campaign of mutated products, 23 of 45 passed the loop-only gate) the
gate is a list of named checks in three groups, each a :class:`GateCheck` with its
margin (``to_dict``: ``margin``, ``relative_margin``):

1. **Algebraic checks** (:mod:`~morfeo_calib.runner.algebraic_checks`), before any loop:
   ``Mc``/``H`` from their factors, ``Mc`` blind to the runner's own LGS tip/tilt/focus,
   ``D_DM`` per DM and per mode, each filter against the configuration (rate, delay,
   response, ramp, closed-loop stability on the *configured* plant), each LO and Ref
   look-up-table pattern against the runner's own NGS interaction. If one fails the loop
   is not run (``run.loop_run`` false). A malformed set raises
   :class:`~morfeo_calib.errors.ProductIntegrityError` (exit 3) naming the product.
2. **Closed loop** (:func:`checks_of`) on the configuration's rate and delay
   (:func:`config_plant`), with uplink jitter and a differential sodium ramp on the LGS
   (:mod:`~morfeo_calib.runner.lgs_disturbances`), the tip-tilt residual checked on its
   own (``field_tip_tilt_ratio``) and the Strehl threshold scaled with airmass
   (:func:`strehl_threshold_at`).
3. **Paired reference** (:mod:`~morfeo_calib.runner.mmse_reference`,
   :func:`paired_reference_run`): the runner's own MMSE — its layers, Cn², von Kármán
   covariance, SH and noise models, DMs at their true placement; no pipeline code —
   optimal among reconstructors driving the DMs through the products' modes, blind to
   each LGS's tip/tilt/focus. Two checks:

   * ``reference_model_residual_ratio``: the expected tip-tilt-removed field residual of
     the products' static reconstructor ``M2C·Mc`` under the runner's statistics over the
     optimum's — deterministic (no seed spread), so the correct products' ratio is a
     curve of elevation: on mini 1.256 (30°), 1.321 (40°), 1.330 (45°, the maximum),
     1.299 (60°), 1.273 (85°) (bench/results/gate_model_ratio.json, every 5°) →
     threshold 1.355, above the maximum (margin ≥ 1.9 %) and below 1.1 × the minimum
     (1.382): **a product whose model residual is 10 % above the correct one's fails at
     every elevation** (≥ 7.9 % at 30°, ≥ 1.9 % at 45°; tests/integration/
     test_gate_model_ratio.py: gain errors of either sign, a random perturbation, one LGS
     ignored). At 60°, rebuilt consistently from a mutated configuration: two
     reconstruction layers instead of three 1.414 (+8.9 % on the correct products' 1.299),
     the Cn² fractions reversed 1.402 (+7.9 %), projection Tikhonov ×100 1.451, half the
     layer modes 1.453 — all rejected; a projection for the small science field 1.318
     (+1.5 %) and a Cn² profile of 85 % ground layer 1.262 (−2.8 %: better than the
     configured profile's own products) are not degradations of the static reconstructor
     and pass. At 30° two layers and reversed Cn² cost only +0.3 % and +2.5 % (the
     high layer's range doubles and meets the 16 km reconstruction plane) and pass.
   * ``reference_residual_ratio``: the products' closed-loop field residual over that of
     the MMSE closed on the same seed, screens, noise and disturbances (POLC, the
     configuration's controller, the products' LO loop). Correct products: 0.79 – 1.28
     over 8 seeds at 30°, 45°, 60°, 85° (bench/results/gate_margins.json; an earlier
     sweep of seeds 0 – 1 reached 1.34) → threshold 1.5, a gross-error detector. Seeds 0
     and 1 at 60°: HO gain ten times too low 1.21 / 1.69 (rejected by
     ``temporal_filters_ho_response``), two reconstruction layers 1.17 / 1.46, Cn²
     reversed 1.10 / 1.21, small-field projection 1.07 / 1.14, 85 % ground layer
     1.00 / 1.08: none above 1.5 on both seeds.

   The closed-loop ratio of correct products spreads with the seed (0 – 34 % above the
   reference over 0.8 s runs) more than the mutations above move it; the model ratio
   carries the 10 % criterion, the closed-loop one the gross errors.

4. **Pattern run** (:mod:`~morfeo_calib.runner.pattern_checks`), opt-in
   (``validation.lo_pattern_segment_frames`` > 0; default 0): every LO validity pattern
   forced for a segment of a second closed loop on the same model, each judged on its own
   (``lo_pattern_<pattern>_tip_tilt_ratio``). Not on by default: its per-segment figure
   is too noisy (correct products up to 4.5 on the sweep, 3 false positives in 24 runs at
   threshold 2); the algebraic ``lo_lut_<pattern>`` checks judge every pattern's matrix.

5. **Ref step** (:mod:`~morfeo_calib.runner.ref_step`, ``validation.ref_step_check``,
   on by default): the Ref loop, accelerated to 0.03 per Ref cycle, removing a 50 nm
   LGS-path astigmatism in closed loop (four linear runs on the same frozen screens and
   noise: the response to the disturbance alone); the loop gain fitted from its trajectory over
   the configured one (``ref_step_gain_error`` = ``|log₂ ratio|`` ≤ 1). Mini at 60°, seed
   0: correct products 0.74 (fit RMS 0.025); Ref matrices sign-flipped or ``Π P E``
   sign-flipped: the offset grows (3.6× the disturbance, fit RMS 1.5: ``inf``); matrices
   ×0.1: 0.074 (rejected); ×3: 1.92 and the filter ×2.5: 1.61 (not rejected here: both
   are the algebraic checks', ``ref_lut_<pattern>_gain`` and
   ``temporal_filters_ref_response``).

6. **Degraded patterns** (:mod:`~morfeo_calib.runner.degraded_checks`,
   :mod:`~morfeo_calib.runner.degraded_loop`; issue 29): every degraded command matrix
   stored at the node (mini: 6 one-LGS-missing + 15 two-missing patterns) is judged, after
   the nominal products, by ``degraded_<pattern>_factors`` (its ``Mc`` against the exact
   update of its recorded inputs, probed), ``_missing_wfs_weight``, ``_polc_h_consistent``,
   ``_ttf_blind`` and ``_model_residual_ratio`` (the runner's statistics without those LGS,
   against the runner's optimum of the same pattern). Correct mini products at 30/45/60/85°:
   factors ≤ 2.3e-15, missing weight 0, H ≤ 9.1e-16, TT/focus leak ≤ 4.4e-4; model ratio
   1.2485 – 1.3287 with one LGS missing (30° lowest, 45° highest: the nominal's curve) →
   ``validation.max_degraded_model_residual_ratio`` 1.355, as the nominal's (margin ≥ 2.0 %,
   below 1.1 × the minimum: a matrix 10 % worse fails at every elevation of the sweep);
   1.271 – 1.497 with two (two opposite LGS of the ring at 30° the highest) →
   ``max_degraded_two_missing_model_residual_ratio`` 1.55 (margin ≥ 3.4 %; a matrix is
   rejected 3.5 – 22 % above its correct model residual, by pattern and elevation).
   Mutations at 60°, written under their own keys with valid checksums
   (tests/integration/test_gate_degraded_mutations.py): the ``011111`` and ``101111``
   matrices swapped: ``_factors`` 0.92, ``_missing_wfs_weight`` 0.45, model ratio 1.62; the
   nominal ``Mc`` and ``H`` under the ``011011`` key: 0.86, 0.57, 1.59; LGSWFS3's block of
   ``011111`` sign-flipped, ``H`` rebuilt to match: 0.86 and 2.44 (``H`` consistent); the
   nominal ``Mc`` with the lost columns zeroed (``H`` consistent, blind to the lost WFS):
   ``_factors`` 0.45 – 0.72, model ratio 1.49 (``011111``), 1.57 (``001111``), 1.59
   (``011011``) — all rejected; ``Mc_K`` × 1.1 or × 0.9 with ``H`` to match: ``_factors``
   0.1 (the model ratio alone, 1.352 and 1.301, would not reject them).

   Closed loop (``validation.degraded_patterns``): the selected patterns run with their
   WFSs inhibited for ``degraded_steps`` frames (default ``steps``), each beside the
   runner's MMSE of the same pattern on the same screens, noise and disturbances, judged by
   the standard checks (``degraded_<pattern>_loop_stable_frames``, ``_field_residual_ratio_
   tt_removed``, ``_field_strehl_k_tt_removed_min``, ``_command_growth``,
   ``_residual_growth``, ``_field_tip_tilt_ratio``) and
   ``degraded_<pattern>_reference_residual_ratio``, at the nominal loop's thresholds (none
   loosened). Default ``rotate``: one one-missing pattern per gate run, the seed's
   (index seed mod 6 on mini), so that a campaign of seeds runs each;
   ``one_missing`` (every one-missing pattern), ``all``, ``none`` behind the flag
   (``validate --degraded-patterns``). Correct mini products, 400 frames, one-missing
   patterns (seeds 0 – 3 × 30/45/60/85°, a different pattern each, and the six at 60°,
   seed 0): residual ratio 0.31 – 0.73 (≤ 0.85), Strehl minimum 0.017 – 0.48 (≥ 0.02
   scaled by airmass, :func:`strehl_threshold_at`: 0.0011 at 30°, where the minimum
   falls), command growth 0.92 – 1.16 and residual growth 0.87 – 1.18 (≤ 2), tip-tilt
   ratio 0.14 – 0.80 (≤ 1), reference ratio 0.87 – 1.31 (≤ 1.5), every frame stable.
   Shorter runs are noisier (200 frames, the six patterns at 60°, seed 0: reference ratio up to
   1.42), hence ``degraded_steps`` defaults
   to ``steps`` and the default runs one pattern, not six short ones.

   Cost on mini, in CPU seconds of the gate process (measured at a load average of 6 – 13
   on two shared cores, where wall times ran 3 – 7 × longer; the nominal gate alone ran
   20 s wall at a load of 1.7): the runner's statistics 2.4 s, once;
   the algebraic and model checks 0.4 – 0.65 s per pattern, 13.5 – 15.5 s for all 21; one
   pattern's closed loop with its paired reference (2 × 400 frames) 8 – 19 s. The default
   gate at 60° (nominal products, the 21 patterns' checks, one pattern's loops): 47.7 –
   48.7 s CPU (150 s wall at a load of 8; ``none``: 36.4 s CPU); ``one_missing`` adds five
   loop pairs, ≈ +40 – 95 s; ``all`` twenty, ≈ +160 – 380 s. One model serves every
   pattern (WFSs inhibited and restored, noise restarted), each pattern's matrices and results
   are released before the next: the peak
   is one loop's plus one pattern's matrices; without ``validation.paired_reference``
   (full scale) neither the runner's statistics nor the paired loop is computed. Full
   scale (not measured here): per pattern a Cholesky of ``Ŝ`` (|M|³/3: 0.09 TFLOP with one
   LGS lost, 0.7 with two), the ``B̂`` rows of the lost WFS read (1 / 2 GB in float32,
   held in float64) and one product with the stored ``Mc`` and ``PiPR`` (no copy of
   either); the closed loop of each looped pattern costs one nominal gate loop.

7. **NCPA tables** (:mod:`~morfeo_calib.runner.ncpa_checks`,
   :mod:`~morfeo_calib.runner.ref_gain_checks`, by default whenever the store holds
   them): the NCPA LUT at its nodes and at ten conditions over its axes against the
   runner's own NCPA model (``ncpa_lut_*``), the Ref gain table against the runner's own
   optimum of its Ref loop, with its sign, order and axes (``ref_gain_lut_*``);
   about 2 s on mini. The closed-loop NCPA check (``ncpa.validation``, opt-in) runs
   the preset of the store's LUT.

8. **Coverage** (:mod:`~morfeo_calib.runner.coverage`, issue 29; last, by
   :func:`with_coverage`): every check lists the store keys of the products it read
   (``GateCheck.products``; a closed-loop check the products the loop applied — its
   look-up-table entries only for the validity patterns it met). The products judged
   are those *of the node validated*: what the pipeline plans for the configuration at
   the gate's elevation (every stage of the default graph: the HO chain at that node, the
   node-independent products, every LGS pattern's degraded command matrix, every LUT
   entry) that the store holds — the build's manifest first, as the loop loads them; a
   versioned product (``inputs.parent``, the NCPA LUT after a telemetry update) by its
   newest version, the one the RTC loads — and the store's products of the types no
   stage writes for this configuration at that elevation (or without one). Products of
   other nodes or configurations, and superseded versions, are not judged here. Each
   product's stage (or type) declares how it is judged
   (:class:`~morfeo_calib.products.registry.GateCoverage`); one the RTC reads that no
   check matching its declared patterns read — or one of an undeclared stage or type —
   fails the check ``products_unjudged`` (its ``products`` name them). The report's
   ``coverage`` (``to_dict()["coverage"]``: key → type, stage, conditions, kinds,
   judged, checks) lists every product of the node with the checks that read it.
   The LO and Ref look-up-table checks (``lo_lut_<pattern>``, ``ref_lut_<pattern>_*``)
   and the loops read the ``multirate_lut`` entries the RTC applies, the all-valid one
   included (:mod:`~morfeo_calib.runner.loop_products`), never a reconstructor's copy.

More checks (e.g. a multivariable loop analysis) slot in as further :class:`GateCheck`
entries of group 1 or 2.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from morfeo_calib.config.conditions import configured_elevation, zenith_from_elevation
from morfeo_calib.config.models import DMMisregistration, SystemConfig
from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products.store import Store
from morfeo_calib.runner.algebraic_checks import (
    AlgebraicThresholds,
    ProductSet,
    algebraic_checks,
    factor_checks,
    load_product_set,
    without_factors,
)
from morfeo_calib.runner.checks import GateCheck  # noqa: F401
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.coverage import coverage_checks, loop_keys, node_products
from morfeo_calib.runner.lgs_disturbances import LGSDisturbance
from morfeo_calib.runner.loop import LoopProducts, LoopResult, load_products, run_loop
from morfeo_calib.runner.loop_analysis import loop_analysis_checks
from morfeo_calib.runner.loop_verdicts import (  # noqa: F401  (the gate's API)
    GateThresholds,
    checks_of,
    config_plant,
    field_residual_ratio,
    field_tip_tilt_ratio,
    residual_ratio,
    strehl_threshold_at,
)
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.propagation import Misregistration


def runner_misregistration(m: DMMisregistration) -> Misregistration:
    """A configuration's DM placement as the runner's own :class:`Misregistration`.

    Same convention (``q = R(rotation)·S·p + shift``, shifts [m] in the DM plane, the
    stretch terms dimensionless); only the rotation changes unit, degrees → radians.
    """
    return Misregistration(
        shift_x_m=float(m.shift_x_m),
        shift_y_m=float(m.shift_y_m),
        rotation_rad=math.radians(float(m.rotation_deg)),
        magnification=float(m.magnification),
        anamorphosis_0=float(m.anamorphosis_0),
        anamorphosis_45=float(m.anamorphosis_45),
    )


def true_dm_misregistration(cfg: SystemConfig) -> dict[str, Misregistration]:
    """The runner's true placement of every DM of ``cfg``, by name.

    A DM named in ``cfg.validation.true_dm_misregistration`` is placed there; any other
    is truly where ``cfg.dms[i].misregistration`` says (its calibrated placement). DMs
    whose placement is the identity are left out (the runner's default).
    """
    named = cfg.validation.true_dm_misregistration
    unknown = set(named) - {d.name for d in cfg.dms}
    if unknown:
        raise ValueError(f"validation.true_dm_misregistration: unknown DM(s) {sorted(unknown)}")
    out = {}
    for dm in cfg.dms:
        m = runner_misregistration(named.get(dm.name, dm.misregistration))
        if m != Misregistration():
            out[dm.name] = m
    return out


def runner_options(cfg: SystemConfig, base: RunnerOptions | None = None) -> RunnerOptions:
    """The gate's :class:`RunnerOptions` for ``cfg``: ``base`` (default options when
    ``None``) with the DMs' true placement of :func:`true_dm_misregistration`; a DM that
    ``base.dm_misregistration`` names keeps that placement (explicit options win, DM by
    DM; name a DM with ``Misregistration()`` to place it nominally)."""
    opt = base or RunnerOptions()
    return replace(
        opt, dm_misregistration={**true_dm_misregistration(cfg), **opt.dm_misregistration}
    )


def _json_number(x):
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


@dataclass(frozen=True)
class GateReport:
    """Outcome of :func:`validate`: the checks, the run's metrics and its provenance."""

    checks: tuple[GateCheck, ...]
    metrics: dict
    run: dict
    thresholds: GateThresholds
    products: dict[str, str] = field(default_factory=dict)
    #: per product of the node judged, the checks that read it (:mod:`~morfeo_calib.
    #: runner.coverage`; empty when the gate ran on products without their store)
    coverage: dict[str, dict] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> list[GateCheck]:
        return [c for c in self.checks if not c.passed]

    def summary(self) -> str:
        return "\n".join(c.describe() for c in self.checks)

    def to_dict(self) -> dict:
        def clean(obj):
            if isinstance(obj, dict):
                return {str(k): clean(v) for k, v in obj.items()}
            if isinstance(obj, list | tuple):
                return [clean(v) for v in obj]
            if isinstance(obj, np.ndarray):
                return clean(obj.tolist())
            if isinstance(obj, np.generic):
                return clean(obj.item())
            return _json_number(obj)

        return clean(
            {
                "passed": self.passed,
                "checks": [
                    {**asdict(c), "margin": c.margin, "relative_margin": c.relative_margin}
                    for c in self.checks
                ],
                "metrics": self.metrics,
                "run": self.run,
                "thresholds": asdict(self.thresholds),
                "products": self.products,
                "coverage": self.coverage,
            }
        )


def dm_interaction_mismatch(cfg: SystemConfig, pm: PhysicalModel, products: LoopProducts) -> dict:
    """Per DM: ‖D_product − D_runner‖_F / ‖D_runner‖_F over the LGS slopes, for loop
    products (:func:`~morfeo_calib.runner.algebraic_checks.dm_interaction_mismatch`)."""
    if products.d_dm is None:
        raise ValueError("the loop products carry no D_DM (loaded for an LGS validity pattern)")
    return _dm_mismatch(cfg, pm, products.m2c, products.d_dm)


def field_uniformity(result: LoopResult) -> dict:
    """K Strehl (tip-tilt removed) over the science field: min, max, and the uniformity
    figures std/mean and (max − min)/mean (0 for a perfectly uniform correction)."""
    s = np.asarray(result.strehl_tt_removed)[result.in_field]
    mean = float(np.mean(s)) if s.size else math.nan
    ok = s.size and math.isfinite(mean) and mean > 0
    return {
        "field_strehl_k_tt_removed_min": float(np.min(s)) if s.size else math.nan,
        "field_strehl_k_tt_removed_max": float(np.max(s)) if s.size else math.nan,
        "field_strehl_std_over_mean": float(np.std(s) / mean) if ok else math.inf,
        "field_strehl_peak_to_valley_over_mean": float(np.ptp(s) / mean) if ok else math.inf,
    }


def modal_psd(result: LoopResult) -> dict:
    """Welch PSDs of the HO modal residual after settling, summed over each DM's modes
    [m²/Hz] (one-sided), on a common frequency axis [Hz]; empty without one (accumulated
    by the loop: :attr:`LoopResult.modal_residual_psd`)."""
    psd = result.modal_residual_psd
    if psd is None or result.rate_hz <= 0:
        return {}
    return {
        "frequency_hz": psd.frequency_hz.tolist(),
        "dms": {name: psd.psd[:, sl].sum(axis=1).tolist() for name, sl in result.dm_modes.items()},
    }


def metrics_of(result: LoopResult) -> dict:
    """Per-direction and per-DM metrics of a run, JSON-able (nm, Strehl at K)."""
    f = result.in_field
    return {
        "directions": [
            {
                "label": lab,
                "theta_arcsec": [float(v) for v in th],
                "in_field": bool(inf),
                "wfe_nm": float(w),
                "wfe_tt_removed_nm": float(wt),
                "open_loop_wfe_nm": float(o),
                "open_loop_wfe_tt_removed_nm": float(ot),
                "strehl_k": float(s),
                "strehl_k_tt_removed": float(st),
                "tip_tilt_nm": float(tt),
            }
            for lab, th, inf, w, wt, o, ot, s, st, tt in zip(
                result.labels,
                result.theta_arcsec,
                result.in_field,
                result.wfe_nm,
                result.wfe_tt_removed_nm,
                result.open_loop_wfe_nm,
                result.open_loop_wfe_tt_removed_nm,
                result.strehl,
                result.strehl_tt_removed,
                result.tip_tilt_nm,
                strict=True,
            )
        ],
        "field_wfe_nm": result.field_mean(result.wfe_nm),
        "field_wfe_tt_removed_nm": result.field_mean(result.wfe_tt_removed_nm),
        "field_open_loop_wfe_nm": result.field_mean(result.open_loop_wfe_nm),
        "field_open_loop_wfe_tt_removed_nm": result.field_mean(result.open_loop_wfe_tt_removed_nm),
        "field_strehl_k_mean": float(np.mean(result.strehl[f])),
        "field_strehl_k_tt_removed_mean": float(np.mean(result.strehl_tt_removed[f])),
        **field_uniformity(result),
        "field_tip_tilt_nm": result.field_mean(result.tip_tilt_nm),
        "field_open_loop_tip_tilt_nm": result.field_mean(result.open_loop_tip_tilt_nm),
        "ngs_loops": dict(result.ngs),
        "modal_psd": modal_psd(result),
        "stroke_rms_nm": dict(result.stroke_rms_nm),
        "stroke_max_nm": dict(result.stroke_max_nm),
        "command_growth": result.command_growth,
        "residual_growth": result.residual_growth,
        "diverged": result.diverged,
        "frames_run": result.frames_run,
        "settle_frames": result.settle_frames,
        "time_s": result.time_s,
        "field_wfe_tt_removed_nm_series": result.field_wfe_tt_removed_nm_series,
    }


def validate_products(
    cfg: SystemConfig,
    products: LoopProducts,
    *,
    elevation_deg: float,
    seed: int = 0,
    thresholds: GateThresholds | None = None,
    options: RunnerOptions | None = None,
    inhibited: tuple[str, ...] = (),
    product_set: ProductSet | None = None,
    algebraic: AlgebraicThresholds | None = None,
    lgs_disturbances: bool = True,
    loop_after_algebraic_failure: bool = False,
    paired_reference: bool | None = None,
) -> tuple[GateReport, LoopResult | None]:
    """Check ``products`` and run the loop on them (what :func:`validate` does after lookup).

    Order: the runner's model is built; with a ``product_set``
    (:func:`~morfeo_calib.runner.algebraic_checks.load_product_set`) the algebraic
    checks run first, and when one fails the loop is not run (``result`` is ``None``)
    unless ``loop_after_algebraic_failure``; then the closed loop, on the configuration's
    plant (:func:`config_plant`), with the LGS-only disturbances of ``cfg.validation``
    (:class:`~morfeo_calib.runner.lgs_disturbances.LGSDisturbance`) unless
    ``lgs_disturbances`` is false; then, unless ``paired_reference`` is false (default:
    ``validation.paired_reference``), a WFS is ``inhibited`` or the loop diverged, the
    paired reference (:func:`paired_reference_run`) and the ratio check
    ``reference_residual_ratio``.
    Without a ``product_set`` the DM interaction check runs
    alone before the loop, as it always did.

    ``thresholds`` default to the configuration's (:meth:`GateThresholds.from_config`);
    ``options`` are used as given (:func:`runner_options` adds the config's true DM
    placement; :func:`validate` applies it). ``inhibited`` names WFS that deliver zero
    slopes for the whole run (e.g. the LGS a degraded command matrix was built without).
    """
    th = thresholds or GateThresholds.from_config(cfg)
    th = replace(th, min_field_strehl=strehl_threshold_at(cfg, th.min_field_strehl, elevation_deg))
    if paired_reference is None:
        paired_reference = bool(cfg.validation.paired_reference)
    steps = int(th.steps)
    products = config_plant(cfg, products)
    rate = products.ho.rate_hz
    base = options or RunnerOptions(oversampling=int(cfg.validation.oversampling))
    duration = max(base.duration_s, steps / rate)
    opt = replace(base, duration_s=duration)
    alg = replace(
        algebraic or AlgebraicThresholds(),
        max_dm_interaction_mismatch=th.max_dm_interaction_mismatch,
    )
    factors = None
    if product_set is not None:  # Mc, H from their factors first, then R, P are dropped
        factors = factor_checks(cfg, product_set, alg)
        if factors is not None:
            product_set = without_factors(product_set)
    pm = PhysicalModel(
        cfg, zenith_angle_deg=zenith_from_elevation(elevation_deg), seed=seed, options=opt
    )
    for name in inhibited:
        pm.inhibit(name)
    if product_set is not None:
        pre = algebraic_checks(cfg, pm, product_set, alg, factors)
        keys = dict(product_set.keys)
        product_set = None  # R and P (5 + 2 GB at full scale) are not needed any more
    elif products.d_dm is not None:
        keys = dict(products.keys)
        read = (keys.get("polc"), keys.get("modal_basis"))
        pre = tuple(
            _check(f"dm_interaction_{dm}", v, th.max_dm_interaction_mismatch, "<=", products=read)
            for dm, v in _dm_mismatch(cfg, pm, products.m2c, products.d_dm).items()
        )
    else:
        keys, pre = dict(products.keys), ()
    # The loop analysis of what the products close (worst mode's ‖S‖∞, unstable modes):
    # reported always; the loop is still run when only these fail, to show the divergence.
    analysis = loop_analysis_checks(cfg, products)
    run = {
        "config": cfg.name,
        "elevation_deg": float(elevation_deg),
        "seed": int(seed),
        "steps": steps,
        "rate_hz": rate,
        "law": products.law,
        "delay_frames": products.ho.delay,
        "plant": "configuration",
        "noise": opt.noise,
        "oversampling": opt.oversampling,
        "lgs_jitter_rms_arcsec": cfg.validation.lgs_jitter_rms_arcsec if lgs_disturbances else 0,
        "sodium_differential_m": cfg.validation.sodium_differential_m if lgs_disturbances else 0,
        "true_dm_misregistration": {name: asdict(m) for name, m in opt.dm_misregistration.items()},
        "loop_run": True,
    }
    if cfg.validation.true_wfs_pupil:  # the runner's true pupil images (when set)
        run["true_wfs_pupil"] = {
            name: r.model_dump(mode="json") for name, r in cfg.validation.true_wfs_pupil.items()
        }
    if not all(c.passed for c in pre) and not loop_after_algebraic_failure:
        run["loop_run"] = False
        report = GateReport(
            checks=pre + analysis, metrics={}, run=run, thresholds=th, products=keys
        )
        return report, None
    dist = None
    if lgs_disturbances:
        v = cfg.validation
        dist = LGSDisturbance(pm, steps, jitter_rms_arcsec=v.lgs_jitter_rms_arcsec,
                              sodium_differential_m=v.sodium_differential_m, seed=seed)  # fmt: skip
    result = run_loop(pm, products, steps, settle_frames=th.settle_frames, lgs_disturbance=dist)
    applied = loop_keys(products, result)  # what the loop ran (its LUT patterns included)
    checks = pre + analysis + checks_of(result, steps, th, applied)
    metrics = metrics_of(result)
    if paired_reference and not inhibited and not result.diverged:
        from morfeo_calib.runner.mmse_reference import runner_statistics

        stats = runner_statistics(pm)
        model = reference_model_ratio(stats, products)
        ref = paired_reference_run(cfg, pm, products, seed, steps, th, lgs_disturbances,
                                   stats, model.pop("reconstructor"))  # fmt: skip
        ratio = residual_ratio(result, ref)
        metrics["reference"] = {
            "kind": "runner_mmse",
            "field_wfe_tt_removed_nm": ref.field_mean(ref.wfe_tt_removed_nm)
            if not ref.diverged
            else math.inf,
            "field_tip_tilt_nm": ref.field_mean(ref.tip_tilt_nm) if not ref.diverged else math.inf,
            "diverged": ref.diverged,
            "model_residual_nm": model["products_nm"],
            "model_optimum_nm": model["optimum_nm"],
            "model_open_loop_nm": model["open_loop_nm"],
            "node_pitch_m": stats.node_pitch_m,
        }
        static = (products.keys.get("command_matrix"), products.keys.get("modal_basis"))
        checks = checks + (
            _check("reference_residual_ratio", ratio, th.max_reference_residual_ratio, "<=",
                   products=applied),
            _check("reference_model_residual_ratio", model["ratio"],
                   th.max_reference_model_residual_ratio, "<=", products=static),
        )  # fmt: skip
    seg = int(th.lo_pattern_segment_frames)
    if seg > 0 and products.lo is not None and not inhibited and not result.diverged:
        from morfeo_calib.runner.pattern_checks import lo_pattern_checks

        settle = min(steps // 4, steps - 7 * seg) if steps > 7 * seg else 0
        if settle > 0:
            lim = th.max_lo_pattern_tip_tilt_ratio
            pat, figures = lo_pattern_checks(pm, products, settle=settle, segment=seg,
                                             threshold=lim)  # fmt: skip
            checks = checks + pat
            metrics["lo_patterns"] = figures
    if th.ref_step_check and products.truth is not None and not inhibited and not result.diverged:
        from morfeo_calib.runner.ref_step import ref_step_checks

        step, figures = ref_step_checks(cfg, pm, products)
        checks = checks + step
        metrics["ref_step"] = figures
    report = GateReport(checks=checks, metrics=metrics, run=run, thresholds=th, products=keys)
    return report, result


def reference_model_ratio(stats, products: LoopProducts) -> dict:
    """The products' static reconstructor ``M2C·Mc`` against the runner's MMSE optimum in
    the same modes, both by their expected tip-tilt-removed field residual under the
    runner's own statistics (:func:`~morfeo_calib.runner.mmse_reference.
    expected_residual`): deterministic, no realisation spread (nm, their ratio, and the
    optimum's modal reconstructor)."""
    from morfeo_calib.runner.mmse_reference import expected_residual, mmse_reconstructor

    b = products.m2c_blockdiag()
    r_opt = mmse_reconstructor(stats, b)
    opt = expected_residual(stats, b @ r_opt)
    prod = expected_residual(stats, b @ products.mc)
    return {
        "reconstructor": r_opt,
        "products_nm": prod / 1e-9,
        "optimum_nm": opt / 1e-9,
        "open_loop_nm": math.sqrt(stats.open_loop / stats.n_points) / 1e-9,
        "ratio": prod / opt if opt > 0 else math.inf,
    }


def paired_reference_run(
    cfg: SystemConfig,
    pm: PhysicalModel,
    products: LoopProducts,
    seed: int,
    steps: int,
    th: GateThresholds,
    lgs_disturbances: bool = True,
    statistics=None,
    reconstructor: np.ndarray | None = None,
) -> LoopResult:
    """The paired reference's closed loop (:func:`~morfeo_calib.runner.reference.
    mmse_reference_products`: the runner's own MMSE) on the products' model ``pm`` (same
    screens; its noise sequence restarted, the LGS-only disturbances drawn again from the
    same seed): one model in memory, not two."""
    from morfeo_calib.runner.reference import mmse_reference_products

    pm.reset_noise()
    pm.set_sodium_altitude_error(0.0)
    ref = mmse_reference_products(cfg, pm, products, statistics, reconstructor)
    dist = None
    if lgs_disturbances:
        v = cfg.validation
        dist = LGSDisturbance(pm, steps, jitter_rms_arcsec=v.lgs_jitter_rms_arcsec,
                              sodium_differential_m=v.sodium_differential_m, seed=seed)  # fmt: skip
    return run_loop(pm, ref, steps, settle_frames=th.settle_frames, lgs_disturbance=dist)


def _dm_mismatch(cfg, pm, m2c, d_dm):
    from morfeo_calib.runner.algebraic_checks import dm_interaction_mismatch as f

    return f(cfg, pm, m2c, d_dm)


def validate(
    cfg: SystemConfig,
    store: Store,
    elevation_deg: float | None = None,
    seed: int = 0,
    steps: int | None = None,
    *,
    thresholds: GateThresholds | None = None,
    options: RunnerOptions | None = None,
    lgs_disturbances: bool = True,
    degraded_patterns: str | None = None,
) -> GateReport:
    """Validate the store's products for ``cfg`` at ``elevation_deg`` (default: the
    configuration's own, 90° − zenith angle): the algebraic checks, then (when they pass)
    the closed loop on the runner.

    Thresholds and run length come from ``cfg.validation``
    (:meth:`GateThresholds.from_config`) unless ``thresholds`` is given; ``steps``
    overrides either's ``steps``. The physical model's true DM placement comes from the
    configuration (:func:`true_dm_misregistration`: ``validation.true_dm_misregistration``,
    else each DM's ``misregistration``); ``options`` sets the physical model (its
    ``duration_s`` is raised to cover the run; default: ``validation.oversampling``), and a
    DM its ``dm_misregistration`` names takes that placement instead
    (:func:`runner_options`).

    Then the degraded command matrices stored at the node
    (:func:`~morfeo_calib.runner.degraded_loop.gate_degraded`): every pattern's algebraic
    and model checks, and the closed loop of the patterns ``degraded_patterns`` selects
    (default ``validation.degraded_patterns``: ``one_missing``), on a model of their own
    built once the nominal loop's is released.

    A malformed product set (a dataset missing or of the wrong shape) raises
    :class:`~morfeo_calib.errors.ProductIntegrityError` naming the product (CLI exit 3).
    Last, the coverage of the node's products (:func:`with_coverage`, check
    ``products_unjudged``; module docstring, item 6).
    """
    th = thresholds or GateThresholds.from_config(cfg)
    if steps is not None:
        th = replace(th, steps=int(steps))
    elev = configured_elevation(cfg) if elevation_deg is None else elevation_deg
    try:
        products = load_products(cfg, store, elev)
    except (KeyError, ValueError, IndexError) as exc:
        raise ProductIntegrityError(
            f"the product set for elevation {elev:g}° is malformed: {exc}"
        ) from None
    base = options or RunnerOptions(oversampling=int(cfg.validation.oversampling))
    report, _ = validate_products(
        cfg,
        products,
        elevation_deg=elev,
        seed=seed,
        thresholds=th,
        options=runner_options(cfg, base),
        product_set=load_product_set(cfg, store, elev, products),  # freed after its checks
        lgs_disturbances=lgs_disturbances,
    )
    from morfeo_calib.runner.degraded_loop import gate_degraded  # (runner/degraded_loop.py)

    # every stored pattern's algebraic checks; their loops only after the nominal's
    selection = degraded_patterns if report.run.get("loop_run", True) else "none"
    report = gate_degraded(cfg, store, elev, products, report, seed=seed, thresholds=th,
                           options=runner_options(cfg, base), selection=selection,
                           lgs_disturbances=lgs_disturbances)  # fmt: skip
    from morfeo_calib.runner.ncpa_checks import ncpa_table_checks

    report = ncpa_table_checks(cfg, store, products, report, elev)
    if cfg.ncpa.validation is not None:  # the NCPA check, opt-in (runner/ncpa_truth.py)
        from morfeo_calib.runner.ncpa_checks import gate_ncpa

        report = gate_ncpa(cfg, store, products, report)
    return with_coverage(cfg, store, elev, report)


def with_coverage(cfg: SystemConfig, store: Store, elevation_deg: float, report: GateReport):
    """``report`` with its ``coverage`` section and the check ``products_unjudged``
    (:mod:`~morfeo_calib.runner.coverage`): the node's products — what the pipeline
    plans for ``cfg`` at this elevation and the store holds, the newest version of a
    versioned one, and the store's products of stage-less types for this configuration
    at this elevation — each with the checks that read it; one the RTC reads that no
    check declared for it read fails the gate. Run last, after every other check."""
    nodes = node_products(cfg, store, elevation_deg)
    section, unjudged = coverage_checks(nodes, report.checks)
    return replace(report, checks=report.checks + (unjudged,), coverage=section)
