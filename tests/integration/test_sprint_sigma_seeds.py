"""SPRINT's reported 1σ is calibrated over full estimations (reduced bench_sprint_sigma).

Issue 19's acceptance: spread / reported σ in 0.9–1.1 over 200 seeds, uniform and
per-probe noise (0.3 × RMS), 0.3 and 1.0 pitch; ``python -m bench.bench_sprint_sigma``
measures it (``bench/results/sprint_sigma.json``). This keeps the claim checked with
40 seeds per case, each a full :func:`~morfeo_calib.misregistration.estimator.
estimate_pair` run on the runner's independent model at the true placement (the
bench's cases, same code).

Tolerance: the 0.9–1.1 band widened by 2 × the sampling uncertainty of a standard
deviation over 40 seeds, ``1/√(2·39) ≈ 0.113`` (Gaussian estimates) — 0.674–1.326 —
and nothing else. Every seed must be accepted (a correct measurement is never refused
or invalid). The seeds are fixed, so the figures are reproducible.
"""

from __future__ import annotations

import math

import pytest

from bench.bench_sprint_sigma import NOISE_KINDS, TRUTHS, _one_case

N_SEEDS = 40
SE = 1.0 / math.sqrt(2.0 * (N_SEEDS - 1))  # relative sampling uncertainty of the spread
LOW, HIGH = 0.9 - 2.0 * SE, 1.1 + 2.0 * SE


@pytest.mark.heavy
@pytest.mark.parametrize("pitch", sorted(TRUTHS))
@pytest.mark.parametrize("kind", NOISE_KINDS)
def test_spread_over_reported_sigma_over_seeds(pitch, kind):
    _, fig = _one_case(pitch, kind, N_SEEDS)
    assert fig["displacement_pitch"] == pytest.approx(pitch, abs=0.1)
    assert fig["accepted"] == N_SEEDS, fig["reasons"]
    ratios = {k: p["ratio"] for k, p in fig["parameters"].items()}
    assert all(LOW <= r <= HIGH for r in ratios.values()), (ratios, (LOW, HIGH))
