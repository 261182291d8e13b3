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
check does (see :class:`GateThresholds`: 0.091 / 0.161 on DM2 / DM1 for the wrong node,
0.77 on M4 for the stale mis-registration, against ≤ 0.034 for correct products). With the
LO and Ref loops of the products closed, the half-pitch M4 shift also fails the
closed-loop checks (``make run``'s settings, seed 0: residual ratio 5.6, command growth
8.1, dm_interaction_M4 0.79); after ``misreg estimate --from-runner`` and a rebuild: 0.50,
0.96 and 0.035, a pass.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from morfeo_calib.config.models import DMMisregistration, SystemConfig
from morfeo_calib.products.store import Store
from morfeo_calib.runner.loop import LoopProducts, LoopResult, load_products, run_loop
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.propagation import Misregistration


@dataclass(frozen=True)
class GateThresholds:
    """Pass/fail limits of the gate (module docstring for the numbers behind them).

    * ``max_field_residual_ratio``: time-averaged closed-loop WFE, tip-tilt removed, RMS
      over the science-field directions, over the open-loop one (same frames) — ≤ 0.85.
    * ``min_field_strehl``: lowest K-band Maréchal Strehl (tip-tilt removed) over the
      science-field directions — ≥ 0.02.
    * ``max_command_growth`` / ``max_residual_growth``: RMS over the last quarter of the
      averaging window over that of its first quarter, of the HO command norm and of
      the field residual — ≤ 2.0 each.
    * ``max_dm_interaction_mismatch``: per DM, relative Frobenius difference between the
      products' ``D_DM`` (LGS slopes × DM modes) and the runner's own noise-free
      measurement of the same modes on its independent model at this elevation, with its
      true mis-registration — ≤ 0.06. Correct mini products: 0.034 (M4), 0.010 (DM2),
      0.005 (DM1), the runner's first-order sampling error; products of the 30° node at
      60°: 0.036 / 0.091 / 0.161; an M4 really shifted by half a pitch: 0.77, by a tenth
      of a pitch: 0.16.
    * ``steps`` / ``settle_frames``: run length and settling (frames at the HO rate);
      ``settle_frames=None`` is the gain-ramp length plus a quarter of the run, at most
      half of it.

    The defaults are those of the configuration's ``validation`` section
    (:class:`~morfeo_calib.config.models.Validation`); :meth:`from_config` reads a
    configuration's own, the dataclass stays for programmatic use.
    """

    max_field_residual_ratio: float = 0.85
    min_field_strehl: float = 0.02
    max_command_growth: float = 2.0
    max_residual_growth: float = 2.0
    max_dm_interaction_mismatch: float = 0.06
    steps: int = 400
    settle_frames: int | None = None

    @classmethod
    def from_config(cls, cfg: SystemConfig) -> GateThresholds:
        """The thresholds and run length of ``cfg.validation``."""
        v = cfg.validation
        return cls(
            max_field_residual_ratio=float(v.max_field_residual_ratio),
            min_field_strehl=float(v.min_field_strehl),
            max_command_growth=float(v.max_command_growth),
            max_residual_growth=float(v.max_residual_growth),
            max_dm_interaction_mismatch=float(v.max_dm_interaction_mismatch),
            steps=int(v.steps),
            settle_frames=None if v.settle_frames is None else int(v.settle_frames),
        )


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


@dataclass(frozen=True)
class GateCheck:
    """One check: its value, the threshold, the comparison (``<=`` or ``>=``), verdict."""

    name: str
    value: float
    threshold: float
    comparison: str
    passed: bool
    unit: str = "1"

    def describe(self) -> str:
        verdict = "pass" if self.passed else "FAIL"
        return (
            f"{verdict}: {self.name} = {_fmt(self.value)} {self.unit} "
            f"(must be {self.comparison} {_fmt(self.threshold)})"
        )


def _fmt(x: float) -> str:
    return f"{x:.4g}" if math.isfinite(x) else str(x)


def _check(name: str, value: float, threshold: float, comparison: str, unit: str = "1"):
    v = float(value)
    if not math.isfinite(v) and not math.isinf(v):
        ok = False
    elif comparison == "<=":
        ok = v <= threshold
    else:
        ok = v >= threshold
    return GateCheck(name, v, float(threshold), comparison, bool(ok), unit)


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
                "checks": [asdict(c) for c in self.checks],
                "metrics": self.metrics,
                "run": self.run,
                "thresholds": asdict(self.thresholds),
                "products": self.products,
            }
        )


def field_residual_ratio(result: LoopResult) -> float:
    """Closed/open-loop WFE (tip-tilt removed), RMS over the field; ``inf`` if diverged."""
    if result.diverged:
        return math.inf
    ol = result.field_mean(result.open_loop_wfe_tt_removed_nm)
    return result.field_mean(result.wfe_tt_removed_nm) / ol if ol > 0 else math.inf


def dm_interaction_mismatch(cfg: SystemConfig, pm: PhysicalModel, products: LoopProducts) -> dict:
    """Per DM: ‖D_product − D_runner‖_F / ‖D_runner‖_F over the LGS slopes.

    ``D_runner`` is the runner's own push-pull-free (linear, noise-free) response of the
    products' DM modes (their M2C) on its independent DM and SH models — a calibration
    check: a product built for the wrong geometry (elevation node, mis-registration)
    disagrees with what the telescope-side model measures.
    """
    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    rows = np.concatenate(
        [np.arange(pm.slope_slices[w].start, pm.slope_slices[w].stop) for w in lgs]
    )
    out = {}
    col = 0
    for dm in cfg.dms:
        m2c = products.m2c[dm.name]
        theirs = pm.dm_to_slopes[rows][:, pm.command_slices[dm.name]] @ m2c
        ours = products.d_dm[:, col : col + m2c.shape[1]]
        col += m2c.shape[1]
        out[dm.name] = float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))
    return out


def checks_of(result: LoopResult, steps: int, th: GateThresholds) -> tuple[GateCheck, ...]:
    """The gate's checks of one loop run."""
    f = result.in_field
    strehl = float(np.min(result.strehl_tt_removed[f])) if not result.diverged else 0.0
    return (
        _check("loop_stable_frames", result.frames_run, steps, ">=", "frame"),
        _check("field_residual_ratio_tt_removed", field_residual_ratio(result),
               th.max_field_residual_ratio, "<="),
        _check("field_strehl_k_tt_removed_min", strehl, th.min_field_strehl, ">="),
        _check("command_growth", result.command_growth, th.max_command_growth, "<="),
        _check("residual_growth", result.residual_growth, th.max_residual_growth, "<="),
    )  # fmt: skip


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


def modal_psd(result: LoopResult, max_bins: int = 64) -> dict:
    """Welch PSDs of the HO modal residual after settling, summed over each DM's modes
    [m²/Hz] (one-sided), on a common frequency axis [Hz]; empty without a series."""
    from scipy.signal import welch

    x = result.modal_residual_series
    if x is None or x.shape[0] < 16 or result.rate_hz <= 0 or not np.all(np.isfinite(x)):
        return {}
    nper = int(min(x.shape[0], 2 * max_bins))
    f, p = welch(x, fs=result.rate_hz, nperseg=nper, axis=0, detrend="constant")
    return {
        "frequency_hz": f.tolist(),
        "dms": {name: p[:, sl].sum(axis=1).tolist() for name, sl in result.dm_modes.items()},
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
) -> tuple[GateReport, LoopResult]:
    """Run the loop on ``products`` and check it (what :func:`validate` does after lookup).

    ``thresholds`` default to the configuration's (:meth:`GateThresholds.from_config`);
    ``options`` are used as given (:func:`runner_options` adds the config's true DM
    placement; :func:`validate` applies it). ``inhibited`` names WFS that deliver zero
    slopes for the whole run (e.g. the LGS a degraded command matrix was built without).
    """
    th = thresholds or GateThresholds.from_config(cfg)
    steps = int(th.steps)
    rate = products.ho.rate_hz
    base = options or RunnerOptions()
    duration = max(base.duration_s, steps / rate)
    opt = replace(base, duration_s=duration)
    pm = PhysicalModel(cfg, zenith_angle_deg=90.0 - elevation_deg, seed=seed, options=opt)
    for name in inhibited:
        pm.inhibit(name)
    result = run_loop(pm, products, steps, settle_frames=th.settle_frames)
    checks = checks_of(result, steps, th)
    if products.d_dm is not None:
        checks = checks + tuple(
            _check(f"dm_interaction_{dm}", v, th.max_dm_interaction_mismatch, "<=")
            for dm, v in dm_interaction_mismatch(cfg, pm, products).items()
        )
    report = GateReport(
        checks=checks,
        metrics=metrics_of(result),
        run={
            "config": cfg.name,
            "elevation_deg": float(elevation_deg),
            "seed": int(seed),
            "steps": steps,
            "rate_hz": rate,
            "law": products.law,
            "delay_frames": products.ho.delay,
            "noise": opt.noise,
            "true_dm_misregistration": {
                name: asdict(m) for name, m in opt.dm_misregistration.items()
            },
        },
        thresholds=th,
        products=dict(products.keys),
    )
    return report, result


def validate(
    cfg: SystemConfig,
    store: Store,
    elevation_deg: float | None = None,
    seed: int = 0,
    steps: int | None = None,
    *,
    thresholds: GateThresholds | None = None,
    options: RunnerOptions | None = None,
) -> GateReport:
    """Validate the store's HO products for ``cfg`` at ``elevation_deg`` (default: the
    configuration's own, 90° − zenith angle) in closed loop on the runner.

    Thresholds and run length come from ``cfg.validation``
    (:meth:`GateThresholds.from_config`) unless ``thresholds`` is given; ``steps``
    overrides either's ``steps``. The physical model's true DM placement comes from the
    configuration (:func:`true_dm_misregistration`: ``validation.true_dm_misregistration``,
    else each DM's ``misregistration``); ``options`` sets the physical model (its
    ``duration_s`` is raised to cover the run), and a DM its ``dm_misregistration``
    names takes that placement instead (:func:`runner_options`).
    """
    th = thresholds or GateThresholds.from_config(cfg)
    if steps is not None:
        th = replace(th, steps=int(steps))
    elev = 90.0 - cfg.atmosphere.zenith_angle_deg if elevation_deg is None else elevation_deg
    products = load_products(cfg, store, elev)
    report, _ = validate_products(
        cfg,
        products,
        elevation_deg=elev,
        seed=seed,
        thresholds=th,
        options=runner_options(cfg, options),
    )
    if cfg.ncpa.validation is not None:  # the NCPA check, opt-in (runner/ncpa_truth.py)
        from morfeo_calib.runner.ncpa_truth import gate_ncpa

        report = gate_ncpa(cfg, store, products, report)
    return report
