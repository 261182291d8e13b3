"""SPRINT's reported 1σ against the spread of full estimations over noise seeds.

Issue 19's acceptance: spread / reported σ within 0.9–1.1 over 200 seeds, for uniform
and per-probe noise, at 0.3 and 1.0 pitch. Unlike the linearised check
(tests/unit/misregistration/test_estimator_calibration.py), every seed here is one full
run of :func:`~morfeo_calib.misregistration.estimator.estimate_pair` — the code path of
``morfeo-calib misreg estimate`` (chord iterations, trust region, re-centrings, Huber
IRLS, verdict) — from the default working point (no mis-registration).

Measurement (mini, LGSWFS1 × M4, 30° zenith): the push-pull of M4's probe modes on the
**runner's independent model** with M4 truly at the case's mis-registration
(:func:`~morfeo_calib.misregistration.campaign.measure_from_runner`, noise off, one
push-pull pair, 500 nm), built once per case; each seed adds white noise of RMS
``σ_j = 0.3 × rms(m) × scale_j`` to probe column ``j`` and states that ``σ_j`` as the
measurement's noise (scalar for uniform noise, ``scale_j = 1``; per probe,
``scale_j`` evenly spaced in 0.3–1.7). The estimator sees only the matrix and its
stated noise, so adding the noise to a noise-free measurement is exactly a noisy
measurement of that model.

Figures per case and fitted parameter (``bench/results/sprint_sigma.json``):

* ``ratio``: sample standard deviation of the estimates (ddof 1) over the mean
  reported 1σ, with ``ratio_se ≈ ratio / √(2 (n − 1))`` its sampling uncertainty
  (Gaussian estimates) — ≈ 5 % at 200 seeds;
* ``bias_over_sigma``: (mean estimate − truth) / mean reported σ (``± 1/√n``): the
  runner's model differs from the estimator's, so a bias of a fraction of σ is model
  error, not noise;
* ``refused`` / ``invalid``: fraction of seeds refused (``BadMeasurement``) or returned
  invalid — 0 for a correct measurement.

``python -m bench.bench_sprint_sigma [N_SEEDS]`` (default 200).
"""

from __future__ import annotations

import math
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from bench.common import write_result
from morfeo_calib.config import load_config
from morfeo_calib.config.models import DMMisregistration
from morfeo_calib.misregistration.campaign import measure_from_runner
from morfeo_calib.misregistration.estimator import estimate_pair
from morfeo_calib.misregistration.measurement import BadMeasurement, MeasuredInteraction
from morfeo_calib.misregistration.metric import displacement_pitch
from morfeo_calib.misregistration.parameters import vector
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration

MINI = Path(__file__).resolve().parents[1] / "data" / "configs" / "mini.yaml"
WFS, DM, ZENITH = "LGSWFS1", "M4", 30.0
NOISE = 0.3  # noise RMS over the measured matrix's RMS
N_SEEDS = 200
#: True M4 placement per case [m, deg, 1]: displacement ≈ 0.3 and ≈ 1.0 actuator pitch.
TRUTHS = {
    0.3: DMMisregistration(shift_x_m=0.2, shift_y_m=-0.1, rotation_deg=0.3, magnification=0.003),
    1.0: DMMisregistration(shift_x_m=0.62, shift_y_m=-0.3, rotation_deg=1.0, magnification=0.005),
}
NOISE_KINDS = ("uniform", "per-probe")
#: Processes running cases side by side (one BLAS thread each).
WORKERS = 2


def noise_scale(kind: str, n_probes: int) -> np.ndarray:
    """Relative noise RMS per probe column."""
    if kind == "uniform":
        return np.ones(n_probes)
    return np.linspace(0.3, 1.7, n_probes)


def noise_free_measurement(cfg, true: DMMisregistration, basis) -> MeasuredInteraction:
    """The runner's push-pull of M4's probes, M4 truly at ``true`` (noise off)."""
    val = cfg.validation.model_copy(update={"true_dm_misregistration": {DM: true}})
    cfg_true = cfg.model_copy(update={"validation": val})
    (meas,) = measure_from_runner(
        cfg_true, ZENITH, seed=0, noise=False, repeats=1, amplitude_m=500e-9,
        wfs_names=[WFS], dm_names=[DM], bases={DM: basis},
    )  # fmt: skip
    return meas


def run_case(cfg, basis, clean: MeasuredInteraction, kind: str, truth, seeds) -> dict:
    """Full estimations over ``seeds``; figures of the module docstring."""
    names = tuple(cfg.misregistration.parameters)
    m0 = np.asarray(clean.matrix, dtype=float)
    rms = float(np.sqrt(np.mean(m0**2)))
    sigma = NOISE * rms * noise_scale(kind, m0.shape[1])
    stated = float(sigma[0]) if kind == "uniform" else sigma
    values, stds, refused, invalid, reasons = [], [], 0, 0, []
    iterations, recentrings = [], []
    t0 = time.perf_counter()
    for seed in seeds:
        rng = np.random.default_rng(1000 + seed)
        m = m0 + rng.standard_normal(m0.shape) * sigma[None, :]
        meas = MeasuredInteraction(WFS, DM, clean.probe_modes, m, ZENITH, stated)
        try:
            est = estimate_pair(cfg, meas, basis=basis)
        except BadMeasurement as exc:
            refused += 1
            reasons.append(f"seed {seed}: refused: {exc}")
            continue
        if not est.valid:
            invalid += 1
            reasons.append(f"seed {seed}: invalid: {est.reason}")
            continue
        values.append(est.values)
        stds.append(est.std)
        iterations.append(est.iterations)
        recentrings.append(est.recentrings)
    wall = time.perf_counter() - t0
    n = len(values)
    out: dict = {
        "seeds": len(seeds),
        "accepted": n,
        "refused_fraction": refused / len(seeds),
        "invalid_fraction": invalid / len(seeds),
        "reasons": reasons[:10],
        "wall_s": round(wall, 1),
        "mean_iterations": float(np.mean(iterations)) if n else math.nan,
        "mean_recentrings": float(np.mean(recentrings)) if n else math.nan,
        "parameters": {},
    }
    if n < 2:
        return out
    v, s = np.array(values), np.array(stds)
    spread = v.std(axis=0, ddof=1)
    reported = s.mean(axis=0)
    ratio = spread / reported
    bias = (v.mean(axis=0) - truth) / reported
    for k, name in enumerate(names):
        out["parameters"][name] = {
            "truth_si": float(truth[k]),
            "mean_estimate_si": float(v[:, k].mean()),
            "spread_si": float(spread[k]),
            "mean_reported_sigma_si": float(reported[k]),
            "reported_sigma_rel_scatter": float(s[:, k].std(ddof=1) / reported[k]),
            "ratio": float(ratio[k]),
            "ratio_se": float(ratio[k] / math.sqrt(2.0 * (n - 1))),
            "bias_over_sigma": float(bias[k]),
            "bias_se": float(1.0 / math.sqrt(n)),
        }
    return out


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl is a test extra
        return nullcontext()
    return threadpool_limits(1)


def _one_case(pitch: float, kind: str, n_seeds: int) -> tuple[str, dict]:
    """One case in this process (one BLAS thread: the cases run side by side)."""
    with _one_blas_thread():
        cfg = load_config(MINI)
        basis = modal_basis(cfg, plane_models(cfg)[DM])
        names = tuple(cfg.misregistration.parameters)
        true = TRUTHS[pitch]
        mis = Misregistration(  # the estimator's convention (rotation in rad)
            shift_x_m=true.shift_x_m,
            shift_y_m=true.shift_y_m,
            rotation_rad=math.radians(true.rotation_deg),
            magnification=true.magnification,
        )
        t0 = time.perf_counter()
        clean = noise_free_measurement(cfg, true, basis)
        t_meas = time.perf_counter() - t0
        fig = run_case(cfg, basis, clean, kind, vector(mis, names), range(n_seeds))
        fig["displacement_pitch"] = float(displacement_pitch(cfg, DM, mis, Misregistration()))
        fig["measurement_s"] = round(t_meas, 1)
    label = f"{kind}@{pitch}pitch"
    print(_summary(label, fig), flush=True)
    return label, fig


def cases(n_seeds: int = N_SEEDS, pitches=(0.3, 1.0), kinds=NOISE_KINDS, workers=WORKERS) -> dict:
    """All cases, ``workers`` processes side by side: ``{"<kind>@<pitch>": figures}``."""
    from concurrent.futures import ProcessPoolExecutor

    todo = [(p, k) for p in pitches for k in kinds]
    with ProcessPoolExecutor(max_workers=min(workers, len(todo))) as pool:
        futures = [pool.submit(_one_case, p, k, n_seeds) for p, k in todo]
        return dict(f.result() for f in futures)


def _summary(label: str, fig: dict) -> str:
    par = ", ".join(
        f"{k} {p['ratio']:.3f}±{p['ratio_se']:.3f} (bias {p['bias_over_sigma']:+.2f}σ)"
        for k, p in fig["parameters"].items()
    )
    return (
        f"{label}: {fig['accepted']}/{fig['seeds']} valid "
        f"(refused {fig['refused_fraction']:.3f}, invalid {fig['invalid_fraction']:.3f}), "
        f"{fig['wall_s']} s; spread/σ: {par}"
    )


def main(n_seeds: int = N_SEEDS) -> dict:
    t0 = time.perf_counter()
    figures = {
        "wfs": WFS,
        "dm": DM,
        "zenith_deg": ZENITH,
        "noise_over_rms": NOISE,
        "per_probe_noise_scale": "linspace(0.3, 1.7, n_probes)",
        "acceptance": "spread / mean reported σ in 0.9–1.1 per parameter; 0 refused/invalid",
        "workers": WORKERS,
        "cases": cases(n_seeds),
    }
    figures["wall_s"] = round(time.perf_counter() - t0, 1)
    figures["within_0.9_1.1"] = all(
        0.9 <= p["ratio"] <= 1.1
        for c in figures["cases"].values()
        for p in c["parameters"].values()
    ) and all(c["accepted"] == c["seeds"] for c in figures["cases"].values())
    write_result("sprint_sigma", figures)
    return figures


if __name__ == "__main__":
    raise SystemExit(0 if main(*(int(a) for a in sys.argv[1:2]))["within_0.9_1.1"] else 1)
