"""The gate's degraded-pattern pass (issue 29): every stored degraded command matrix at
the gate's node judged algebraically and against the runner's own model with those LGS
missing (:mod:`~morfeo_calib.runner.degraded_checks`), and the selected patterns run in
closed loop with those WFSs inhibited, each beside the paired reference of the *same*
pattern (the runner's own MMSE without those LGS).

Closed-loop checks of a pattern ``<p>`` (the gate's standard ones, :func:`~morfeo_calib.
runner.gate.checks_of`, prefixed): ``degraded_<p>_loop_stable_frames``,
``_field_residual_ratio_tt_removed``, ``_field_strehl_k_tt_removed_min``,
``_command_growth``, ``_residual_growth``, ``_field_tip_tilt_ratio``, and
``degraded_<p>_reference_residual_ratio`` (the products' field residual over the paired
reference's, same seed, screens, noise and LGS-only disturbances, the same WFSs
inhibited). Which patterns run: ``validation.degraded_patterns`` (:func:`looped_patterns`:
``rotate``, the default, one one-LGS-missing pattern per gate run, the seed's;
``one_missing``; ``all``; ``none``) — the algebraic and model checks judge every stored
pattern whatever the selection. Run length ``validation.degraded_steps`` (default: the gate's
``steps``).

One runner model serves every pattern (the WFSs inhibited and restored around each run,
the noise sequence restarted), and each pattern's products and results are released
before the next: the peak memory is that of one gate loop plus one pattern's matrices.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from morfeo_calib.config.conditions import zenith_from_elevation
from morfeo_calib.config.models import SystemConfig
from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.runner.checks import GateCheck
from morfeo_calib.runner.checks import check as _check
from morfeo_calib.runner.degraded_checks import (
    SELECTIONS,
    DegradedMatrix,
    DegradedThresholds,
    pattern_algebraic_checks,
    read_degraded,
    stored_patterns,
)


def degraded_thresholds(cfg: SystemConfig) -> DegradedThresholds:
    """:class:`DegradedThresholds` with the configuration's model-ratio limits."""
    v = cfg.validation
    return DegradedThresholds(
        max_model_ratio=float(v.max_degraded_model_residual_ratio),
        max_model_ratio_two_missing=float(v.max_degraded_two_missing_model_residual_ratio),
    )


def looped_patterns(patterns, selection: str, seed: int = 0) -> list:
    """The patterns of ``patterns`` that ``selection`` (:data:`SELECTIONS`) runs in closed
    loop: ``rotate``, one one-LGS-missing pattern, the ``seed``'s (index ``seed`` modulo
    their number, in the plan's order: a campaign over seeds runs each in turn);
    ``one_missing``, every one-missing pattern; ``all``; ``none``."""
    if selection not in SELECTIONS:
        raise ValueError(f"degraded_patterns must be one of {SELECTIONS}, got {selection!r}")
    patterns = [tuple(p) for p in patterns]
    if selection == "all":
        return patterns
    one = [p for p in patterns if sum(not v for v in p) == 1]
    if selection == "one_missing":
        return one
    if selection == "rotate" and one:
        return [one[int(seed) % len(one)]]
    return []


class _Inputs:
    """The degraded matrices' recorded inputs, each read once (the nominal ``PiPR`` and
    the TTF basis are shared by every pattern; ``B̂`` is read block by block)."""

    def __init__(self, store):
        self.store = store
        self._cache: dict[tuple[str, str], np.ndarray] = {}

    def _key(self, dm: DegradedMatrix, name: str) -> str:
        key = dm.inputs.get(name)
        if key is None or not self.store.has(key):
            raise ProductIntegrityError(
                f"product command_matrix (key {dm.key}, lgs_validity {dm.label}): its input "
                f"{name} ({key}) is not in the store"
            )
        return key

    def array(self, dm: DegradedMatrix, name: str, dataset: str) -> np.ndarray:
        key = self._key(dm, name)
        if (key, dataset) not in self._cache:
            from morfeo_calib.runner.algebraic_checks import _array

            prod = self.store.read(key, only=(dataset,))
            self._cache[(key, dataset)] = _array(prod, name, dataset, stored_dtype=True)
        return self._cache[(key, dataset)]

    def slope_space(self, dm: DegradedMatrix, lgs: list[str]) -> tuple[dict, list[int]]:
        """The lower blocks of ``B̂`` that involve a missing WFS, and the slopes per LGS."""
        key = self._key(dm, "slope_space_matrix")
        lost = [w for w, ok in enumerate(dm.pattern) if not ok]
        pairs = [(w, v) for w in range(len(lgs)) for v in range(w + 1) if w in lost or v in lost]
        prod = self.store.read(key, only=[f"B/{lgs[w]}/{lgs[v]}" for w, v in pairs])
        try:
            blocks = {(w, v): prod.datasets[f"B/{lgs[w]}/{lgs[v]}"].data for w, v in pairs}
            sizes = [int(n) for n in prod.metadata["n_slopes"]]
        except KeyError as exc:
            raise ProductIntegrityError(
                f"product slope_space_matrix (key {key}) has no {exc}"
            ) from None
        return blocks, sizes


def gate_degraded(
    cfg: SystemConfig,
    store,
    elevation_deg: float,
    nominal,
    report,
    *,
    seed: int = 0,
    thresholds=None,
    options=None,
    lgs_disturbances: bool = True,
    selection: str | None = None,
):
    """``report`` (a :class:`~morfeo_calib.runner.gate.GateReport`) with the degraded
    patterns' checks appended (module docstring) and their figures under
    ``metrics["degraded"]``; unchanged when the store holds no degraded matrix at this
    node. ``nominal``: the gate's :class:`~morfeo_calib.runner.loop.LoopProducts` (its
    modal basis and the node's ``polc`` ``D_DM``); ``thresholds`` the gate's
    :class:`~morfeo_calib.runner.gate.GateThresholds` (the Strehl limit is scaled to
    this elevation's airmass here, as for the nominal loop); ``options`` its runner options;
    ``selection`` overrides ``validation.degraded_patterns``."""
    from morfeo_calib.runner.loop_verdicts import GateThresholds, strehl_threshold_at
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

    selection = cfg.validation.degraded_patterns if selection is None else selection
    looped_patterns([], selection)  # validates the name
    found = stored_patterns(cfg, store, elevation_deg)
    if not found:
        return report
    th = thresholds or GateThresholds.from_config(cfg)
    # the Strehl limit at this elevation's airmass, as the nominal loop's
    th = replace(th, min_field_strehl=strehl_threshold_at(cfg, th.min_field_strehl,
                                                          elevation_deg))  # fmt: skip
    steps = int(cfg.validation.degraded_steps or th.steps)
    base = options or RunnerOptions(oversampling=int(cfg.validation.oversampling))
    rate = float(cfg.loops.ho.rate_hz)
    opt = replace(base, duration_s=max(base.duration_s, steps / rate))
    pm = PhysicalModel(cfg, zenith_angle_deg=zenith_from_elevation(elevation_deg), seed=seed,
                       options=opt)  # fmt: skip
    checks, figures = degraded_pass(cfg, store, elevation_deg, pm, nominal, found,
                                    seed=seed, th=th, steps=steps, selection=selection,
                                    lgs_disturbances=lgs_disturbances)  # fmt: skip
    metrics = {**report.metrics, "degraded": {"selection": selection, "steps": steps,
                                              "patterns": figures}}  # fmt: skip
    keys = {**report.products, **{f"command_matrix/{_label(p)}": k for p, k in found}}
    return replace(report, checks=report.checks + checks, metrics=metrics, products=keys)


def degraded_pass(
    cfg, store, elevation_deg, pm, nominal, found, *, seed, th, steps, selection,
    lgs_disturbances,
) -> tuple[tuple[GateCheck, ...], dict]:  # fmt: skip
    """Every stored pattern of ``found`` (``[(pattern, key)]``) in turn on the model
    ``pm``: its algebraic and model checks, then, when selected and those pass, its
    closed loop (:func:`pattern_loop_checks`)."""
    from morfeo_calib.runner.mmse_reference import modal_statistics, runner_statistics
    from morfeo_calib.runner.reference import measured_interaction
    from morfeo_calib.sensors.noise import noise_covariance

    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    dth = degraded_thresholds(cfg)
    b = nominal.m2c_blockdiag()
    stats = None  # the runner's statistics: as costly as the nominal paired reference's
    if cfg.validation.paired_reference:
        stats = modal_statistics(runner_statistics(pm), b)  # in the products' modes
    noise = noise_covariance(cfg, "lgs", zenith_from_elevation(elevation_deg)).parts
    inputs = _Inputs(store)
    d_zonal = None
    checks: list[GateCheck] = []
    figures: dict = {}
    looped = looped_patterns([p for p, _ in found], selection, seed)
    for pattern, key in found:
        t0 = time.perf_counter()
        dm = read_degraded(store, pattern, key)
        blocks, sizes = inputs.slope_space(dm, lgs)
        if dm.mc.shape != (b.shape[1], sum(sizes)) or len(sizes) != len(pattern):
            raise ProductIntegrityError(
                f"product command_matrix (key {key}, lgs_validity {dm.label}): dataset Mc has "
                f"shape {dm.mc.shape}, expected {(b.shape[1], sum(sizes))}"
            )
        alg, fig, r_opt = pattern_algebraic_checks(
            dm,
            q=inputs.array(dm, "command_matrix", "PiPR"),
            blocks=blocks,
            noise_parts=noise,
            u=inputs.array(dm, "ttf_filter", "basis"),
            sizes=sizes,
            d_dm=nominal.d_dm,
            polc_key=nominal.keys.get("polc"),
            pm=pm,
            lgs=lgs,
            stats=stats,
            modal_key=nominal.keys.get("modal_basis"),
            th=dth,
        )
        del blocks
        fig["checks_wall_s"] = time.perf_counter() - t0
        checks += alg
        fig["closed_loop"] = pattern in looped and all(c.passed for c in alg)
        if fig["closed_loop"]:
            if d_zonal is None and r_opt is not None:  # measured once, every WFS on
                d_zonal = measured_interaction(pm)
            loop, run = pattern_loop_checks(cfg, pattern_products(nominal, dm), pm, pattern,
                                            seed=seed, th=th, steps=steps, stats=stats,
                                            r_opt=r_opt, interaction=d_zonal,
                                            lgs_disturbances=lgs_disturbances)  # fmt: skip
            checks += loop
            fig.update(run, loop_wall_s=time.perf_counter() - t0 - fig["checks_wall_s"])
        figures[_label(pattern)] = fig
        del r_opt, dm
    return tuple(checks), figures


def _label(pattern) -> str:
    from morfeo_calib.runner.pattern_checks import pattern_label

    return pattern_label(pattern)


def pattern_products(nominal, dm: DegradedMatrix):
    """The loop products of a degraded pattern: the stored ``Mc`` and ``H`` of ``dm`` with
    the node's modal basis, filters and NGS loops (those of ``nominal``, which
    :func:`~morfeo_calib.runner.loop.load_products` would load again for the pattern)."""
    keys = {k: v for k, v in nominal.keys.items() if k != "polc"}
    keys["command_matrix"] = dm.key
    h = None if dm.h is None or nominal.law != "polc" else dm.h
    if nominal.law == "polc" and h is None:
        raise ProductIntegrityError(
            f"product command_matrix (key {dm.key}, lgs_validity {dm.label}) has no dataset 'H'"
        )
    return replace(nominal, mc=np.asarray(dm.mc, dtype=float), h=h, d_dm=None, keys=keys)


def pattern_loop_checks(
    cfg, products, pm, pattern, *, seed, th, steps, stats, r_opt, interaction,
    lgs_disturbances,
) -> tuple[tuple[GateCheck, ...], dict]:  # fmt: skip
    """The closed loop of one pattern: its ``products`` (:func:`pattern_products`: the
    stored ``Mc``, ``H``; the node's modal basis, filters and NGS loops) with the missing LGS WFS
    inhibited, then the runner's MMSE of the same pattern (``r_opt``, full width) on the
    same screens, noise and disturbances (``r_opt`` ``None``: no paired reference, as
    without ``validation.paired_reference``); the WFSs are restored afterwards."""
    from morfeo_calib.runner.lgs_disturbances import LGSDisturbance
    from morfeo_calib.runner.loop import run_loop
    from morfeo_calib.runner.loop_verdicts import checks_of, config_plant
    from morfeo_calib.runner.loop_verdicts import residual_ratio as _ratio
    from morfeo_calib.runner.reference import mmse_reference_products

    lab = _label(pattern)
    products = config_plant(cfg, products)
    lost = [w.name for w, ok in zip([w for w in cfg.wfs if w.kind == "lgs"], pattern,
                                    strict=True) if not ok]  # fmt: skip
    v = cfg.validation

    def run(prods):
        pm.reset_noise()
        pm.set_sodium_altitude_error(0.0)
        dist = None
        if lgs_disturbances:
            dist = LGSDisturbance(
                pm,
                steps,
                jitter_rms_arcsec=v.lgs_jitter_rms_arcsec,
                sodium_differential_m=v.sodium_differential_m,
                seed=seed,
            )
        return run_loop(pm, prods, steps, settle_frames=th.settle_frames, lgs_disturbance=dist)

    for name in lost:
        pm.inhibit(name)
    try:
        result = run(products)
        ref = None
        if not result.diverged and r_opt is not None:
            ref_products = mmse_reference_products(cfg, pm, products, stats, r_opt, interaction)
            ref = run(ref_products)
            del ref_products
    finally:
        for name in lost:
            pm.inhibit(name, False)
    keys = tuple(products.keys.values())
    del products
    out = [replace(c, name=f"degraded_{lab}_{c.name}", products=keys)
           for c in checks_of(result, steps, th)]  # fmt: skip
    if r_opt is not None:  # the paired reference of the same pattern
        ratio = math.inf if ref is None else _ratio(result, ref)
        out.append(_check(f"degraded_{lab}_reference_residual_ratio", ratio,
                          th.max_reference_residual_ratio, "<=", products=keys))  # fmt: skip
    figures = {
        "field_wfe_tt_removed_nm": math.inf
        if result.diverged
        else result.field_mean(result.wfe_tt_removed_nm),
        "reference_field_wfe_tt_removed_nm": math.inf
        if ref is None or ref.diverged
        else ref.field_mean(ref.wfe_tt_removed_nm),
        "frames_run": result.frames_run,
    }
    return tuple(out), figures
