"""Closed-loop analysis of a controller C(z) with a pure-delay plant z⁻ᵈ.

Signals and signs
-----------------
Disturbance x, residual e = x − P·c (what the WFS sees), measurement e_m = e + n
(n: measurement noise), command c = C·e_m, open loop L = C·P with P = z⁻ᵈ
(:mod:`morfeo_calib.control.transfer` for the conventions). Then

    e = S·x − N·n,          P·c = N·x + N·n,
    S = 1/(1 + L)  (rejection, "sensitivity"),   N = L/(1 + L)  (noise transfer),

and S + N = 1. Writing L = k·B/A with A = den(C) and B = num(C)·num(P) (polynomials in
z⁻¹), S = A/(A + k·B), N = k·B/(A + k·B), and the closed-loop poles are the roots of
the characteristic polynomial A + k·B. ``k`` is a *gain scale* multiplying the whole
controller; the functions below report gains in the controller's own units
(``k × controller.gain``), so that for ``integrator(0.25)`` a maximum stable gain of
0.618 means C = 0.618/(1 − z⁻¹).

Definitions
-----------
* Frequencies f run from 0 to the Nyquist frequency fs/2; ω = 2π f/fs.
* ‖S‖∞ = max_ω |S(e^{jω})| for a stable closed loop, +∞ for an unstable one.
* Stable gains: those with every closed-loop pole strictly inside the unit circle.
  They can only change at gains k = −1/L₁(e^{jω}) where the unit-gain open loop L₁ is
  real and negative (phase crossovers, ω = 0 and ω = π included); between two such
  gains stability is decided from the roots of A + k·B.
* Maximum stable gain: the upper end of the interval of stable gains that contains the
  nominal gain; when the nominal gain is unstable, the upper end of the nearest stable
  interval below it (NaN when there is none).
* Gain margin: max stable gain / nominal gain (as a factor and in dB); the lower gain
  margin is the lower end of that interval over the nominal gain (−∞ dB when it extends
  down to zero).
* Phase margin: 180° + ∠L(e^{jω_c}) wrapped to (−180°, 180°], the smallest over all
  gain crossovers |L(e^{jω_c})| = 1 (+∞ when |L| never reaches 1).
* −3 dB rejection bandwidth: the lowest frequency at which |S| reaches 1/√2 (−3 dB),
  rising from |S(0)|; 0 when |S(0)| ≥ 1/√2 already (e.g. a very leaky integrator). None
  (NaN) for an unstable closed loop: S(e^{jω}) is then no steady-state response, and no
  disturbance is rejected at any frequency.
* Robust gains (ESO requirement ‖S‖∞ < 2): ‖S‖∞ < s_max ⟺ the Nyquist curve k·L₁ stays
  outside the disc of radius 1/s_max centred on −1. For each ω this excludes one closed
  interval of k (a quadratic inequality); the robust gains are the complement of the
  union of those intervals, intersected with the stable gains.

Everything is evaluated on a frequency grid (uniform in ω plus logarithmic towards 0
plus the angles of the closed-loop poles) and refined locally (zooming for maxima,
bisection for crossings): peaks are located to ~1e-8 rad in ω, crossings to rounding.
A feature narrower than the grid spacing (π/4096) that is not near a closed-loop pole
could be missed; the low-order controllers here have none.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields

import numpy as np

from morfeo_calib.control.transfer import (
    TransferFunction,
    delay,
    padded_sum,
    polyval_zinv,
)

#: The ESO robustness requirement on the rejection function, ‖S‖∞ < 2.
ESO_SENSITIVITY_LIMIT = 2.0
#: Poles with modulus ≥ 1 − STABILITY_TOL count as unstable.
STABILITY_TOL = 1e-12
#: Uniform and logarithmic parts of the ω grid, and the lowest ω/π of the latter.
N_GRID_LINEAR = 4096
N_GRID_LOG = 400
LOG_GRID_MIN = 1e-7
_N_BISECT = 60
_N_ZOOM = 6
_ZOOM_POINTS = 17


# ------------------------------------------------------------------ loop polynomials


@dataclass(frozen=True, eq=False)
class _LoopPolys:
    """A and B of L = k·B/A (z⁻¹ coefficient arrays) and the nominal controller gain."""

    A: np.ndarray
    B: np.ndarray
    gain: float

    def char_poly(self, k: complex) -> np.ndarray:
        """A + k·B (z⁻¹ coefficients; complex for a complex loop gain ``k``)."""
        if isinstance(k, complex) or np.iscomplexobj(k):
            out = np.zeros(max(self.A.size, self.B.size), dtype=complex)
            out[: self.A.size] += self.A
            out[: self.B.size] += k * self.B
            return out
        return padded_sum(self.A, k * self.B)

    def ab(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = np.exp(1j * np.asarray(w, dtype=float))
        return polyval_zinv(self.A, z), polyval_zinv(self.B, z)

    def poles(self, k: complex) -> np.ndarray:
        c = self.char_poly(k)
        if abs(c[0]) < 1e-14 * max(1.0, float(np.max(np.abs(c)))):
            raise ValueError(f"ill-posed loop at gain scale {k:g}: 1 + k·b₀ = 0 (algebraic loop)")
        return np.roots(c).astype(complex)

    def radius(self, k: complex) -> float:
        """Largest closed-loop pole modulus; +∞ for an ill-posed (algebraic) loop."""
        try:
            p = self.poles(k)
        except ValueError:
            return math.inf
        return float(np.max(np.abs(p))) if p.size else 0.0

    def stable(self, k: complex) -> bool:
        return self.radius(k) < 1.0 - STABILITY_TOL


def _polys(controller: TransferFunction, delay_frames: float) -> _LoopPolys:
    """The loop polynomials of C·z⁻ᵈ: the one place a plant delay enters a closed loop
    (the taps of :func:`~morfeo_calib.control.transfer.delay_taps`, fractional delays
    interpolated, never rounded)."""
    plant = delay(delay_frames)
    return _LoopPolys(
        np.asarray(controller.den), np.convolve(controller.num, plant.num), controller.gain
    )


def open_loop(controller: TransferFunction, delay_frames: float) -> TransferFunction:
    """L(z) = C(z)·z⁻ᵈ."""
    return controller * delay(delay_frames)


def rejection_transfer(controller: TransferFunction, delay_frames: float) -> TransferFunction:
    """S(z) = 1/(1 + L) = A/(A + B), from disturbance to residual."""
    lp = _polys(controller, delay_frames)
    return TransferFunction(lp.A, lp.char_poly(1.0))


def noise_transfer(controller: TransferFunction, delay_frames: float) -> TransferFunction:
    """N(z) = L/(1 + L) = B/(A + B), from measurement noise to the applied correction."""
    lp = _polys(controller, delay_frames)
    return TransferFunction(lp.B, lp.char_poly(1.0))


def closed_loop_poles(
    controller: TransferFunction, delay_frames: float, gain_scale: complex = 1.0
) -> np.ndarray:
    """Roots (in z) of the characteristic polynomial A + k·B, k = ``gain_scale`` (complex
    for a mode of complex loop gain, :mod:`~morfeo_calib.control.multivariable`); a
    ``ValueError`` for an ill-posed (algebraic) loop."""
    return _polys(controller, delay_frames).poles(gain_scale)


def closed_loop_radius(
    controller: TransferFunction, delay_frames: float, gain_scale: complex = 1.0
) -> float:
    """Spectral radius of the closed loop (largest |pole| of :func:`closed_loop_poles`),
    +∞ for an ill-posed (algebraic) loop: < 1 − ``STABILITY_TOL`` is stable. The one
    stability figure of every check (the gate's ``temporal_filters_<loop>_stability``,
    the per-mode analysis, :func:`is_stable`)."""
    return _polys(controller, delay_frames).radius(gain_scale)


def is_stable(controller: TransferFunction, delay_frames: float, gain_scale: complex = 1.0) -> bool:
    """True when every closed-loop pole lies strictly inside the unit circle."""
    return _polys(controller, delay_frames).stable(gain_scale)


# ------------------------------------------------------------------ grids and search


def _omega_grid(extra: np.ndarray | None = None) -> np.ndarray:
    parts = [
        np.linspace(0.0, np.pi, N_GRID_LINEAR + 1),
        np.pi * np.logspace(math.log10(LOG_GRID_MIN), 0.0, N_GRID_LOG),
    ]
    if extra is not None and extra.size:
        parts.append(np.clip(extra, 0.0, np.pi))
    return np.unique(np.concatenate(parts))


def frequency_grid_hz(rate_hz: float) -> np.ndarray:
    """The analysis grid in Hz, 0 … rate_hz/2 (uniform plus logarithmic towards 0)."""
    return _omega_grid() * rate_hz / (2.0 * np.pi)


def _bisect(f: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Vectorised bisection for sign changes of ``f`` in [lo, hi] (f(lo)·f(hi) ≤ 0)."""
    lo = np.array(lo, dtype=float)
    hi = np.array(hi, dtype=float)
    flo = f(lo)
    for _ in range(_N_BISECT):
        mid = 0.5 * (lo + hi)
        fm = f(mid)
        same = np.sign(fm) == np.sign(flo)
        lo = np.where(same, mid, lo)
        flo = np.where(same, fm, flo)
        hi = np.where(same, hi, mid)
    return 0.5 * (lo + hi)


def _refine_max(
    f: Callable[[np.ndarray], np.ndarray], lo: float, hi: float, v0: float, w0: float
) -> tuple[float, float]:
    """Zoom on [lo, hi] towards the maximum of ``f``, starting from f(w0) = v0."""
    v_best, w_best = v0, w0
    for _ in range(_N_ZOOM):
        ww = np.linspace(lo, hi, _ZOOM_POINTS)
        vv = f(ww)
        vv = np.where(np.isfinite(vv), vv, -np.inf)
        j = int(np.argmax(vv))
        if vv[j] > v_best:
            v_best, w_best = float(vv[j]), float(ww[j])
        lo, hi = ww[max(j - 1, 0)], ww[min(j + 1, _ZOOM_POINTS - 1)]
    return v_best, w_best


def _zoom_max(
    f: Callable[[np.ndarray], np.ndarray], w: np.ndarray, vals: np.ndarray, n_best: int = 3
) -> tuple[float, float]:
    """Refine the largest local maxima of ``vals = f(w)``; return (max value, its ω)."""
    finite = np.where(np.isfinite(vals), vals, -np.inf)
    n = w.size
    left = np.concatenate([[-np.inf], finite[:-1]])
    right = np.concatenate([finite[1:], [-np.inf]])
    cand = np.flatnonzero((finite >= left) & (finite >= right))
    cand = cand[np.argsort(finite[cand])[::-1][:n_best]]
    best_v, best_w = -np.inf, math.nan
    for i in map(int, cand):
        v_i, w_i = _refine_max(f, w[max(i - 1, 0)], w[min(i + 1, n - 1)], finite[i], w[i])
        if v_i > best_v:
            best_v, best_w = v_i, w_i
    return best_v, best_w


def _pole_angles(lp: _LoopPolys, k: float) -> np.ndarray:
    try:
        return np.abs(np.angle(lp.poles(k)))
    except ValueError:
        return np.zeros(0)


# ------------------------------------------------------------------ peaks


def _peak(lp: _LoopPolys, k: float, which: str) -> tuple[float, float]:
    """(‖T‖∞, ω of the peak) for T = S (``which="s"``) or N; (inf, nan) if unstable."""
    if not lp.stable(k):
        return math.inf, math.nan

    def mag(w: np.ndarray) -> np.ndarray:
        a, b = lp.ab(w)
        top = a if which == "s" else k * b
        return np.abs(top / (a + k * b))

    w = _omega_grid(_pole_angles(lp, k))
    return _zoom_max(mag, w, mag(w))


def sensitivity_peak(
    controller: TransferFunction, delay_frames: float, gain_scale: float = 1.0
) -> float:
    """‖S‖∞ of the loop with the controller scaled by ``gain_scale`` (+∞ if unstable)."""
    return _peak(_polys(controller, delay_frames), gain_scale, "s")[0]


# ------------------------------------------------------------------ stability in gain


def _test_point(lo: float, hi: float) -> float:
    """A gain scale strictly inside (lo, hi), 0 ≤ lo < hi ≤ ∞."""
    if hi == math.inf:
        return 2.0 * lo if lo > 0 else 1.0
    if lo == 0.0:
        return 0.5 * hi
    return math.sqrt(lo * hi)


def _interval_tests(bounds: list[float]) -> list[tuple[float, float, float]]:
    """Intervals (lo, hi, test point) of (0, ∞) cut at the sorted ``bounds``."""
    edges = [0.0, *bounds, math.inf]
    return [(lo, hi, _test_point(lo, hi)) for lo, hi in zip(edges[:-1], edges[1:], strict=True)]


def _merge(intervals: list[tuple[float, float]], rtol: float = 1e-12) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for lo, hi in sorted(intervals):
        if out and lo <= out[-1][1] * (1 + rtol):
            out[-1] = (out[-1][0], max(out[-1][1], hi))
        else:
            out.append((lo, hi))
    return out


def _phase_crossovers(lp: _LoopPolys) -> list[tuple[float, float]]:
    """(critical gain scale k_c = −1/L₁, ω) at every ω where L₁ is real and negative."""
    out: list[tuple[float, float]] = []
    for w_end in (0.0, np.pi):
        a, b = lp.ab(np.array([w_end]))
        if abs(a[0]) > 1e-12 * max(1.0, abs(b[0])):
            l1 = (b[0] / a[0]).real
            if l1 < 0:
                out.append((-1.0 / l1, w_end))

    def im(w: np.ndarray) -> np.ndarray:
        a, b = lp.ab(w)
        return (b * np.conj(a)).imag

    w = _omega_grid()[1:-1]
    v = im(w)
    idx = np.flatnonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)
    exact = np.flatnonzero(v == 0.0)
    roots = np.concatenate([_bisect(im, w[idx], w[idx + 1]), w[exact]])
    if roots.size:
        a, b = lp.ab(roots)
        ok = np.abs(a) > 1e-12 * np.maximum(1.0, np.abs(b))
        l1 = np.where(ok, b / np.where(ok, a, 1.0), 0.0).real
        for lv, wv in zip(l1, roots, strict=True):
            if lv < 0:
                out.append((-1.0 / lv, float(wv)))
    return sorted(out)


def _stable_intervals(lp: _LoopPolys) -> tuple[list[tuple[float, float]], dict[float, float]]:
    """Stable gain-scale intervals, and the ω of each critical gain."""
    cross = _phase_crossovers(lp)
    bounds: list[float] = []
    omega: dict[float, float] = {}
    for k, w in cross:
        if not bounds or k > bounds[-1] * (1 + 1e-12):
            bounds.append(k)
            omega[k] = w
    stable = [(lo, hi) for lo, hi, t in _interval_tests(bounds) if lp.stable(t)]
    return _merge(stable), omega


def _containing(intervals: list[tuple[float, float]], k: float) -> tuple[float, float] | None:
    for lo, hi in intervals:
        if lo < k < hi:
            return lo, hi
    return None


def stable_gain_intervals(
    controller: TransferFunction, delay_frames: float
) -> tuple[tuple[float, float], ...]:
    """Every interval of controller gains (in the controller's units) giving a stable loop."""
    lp = _polys(controller, delay_frames)
    ivs, _ = _stable_intervals(lp)
    return tuple((lo * lp.gain, hi * lp.gain) for lo, hi in ivs)


def _max_stable(ivs: list[tuple[float, float]]) -> tuple[float, float]:
    """(lower, upper) scale ends per the module definition of the maximum stable gain."""
    inside = _containing(ivs, 1.0)
    if inside is not None:
        return inside
    below = [iv for iv in ivs if iv[1] <= 1.0]
    return below[-1] if below else (math.nan, math.nan)


def max_stable_gain(controller: TransferFunction, delay_frames: float) -> float:
    """The maximum stable gain (module docstring), in the controller's gain units."""
    lp = _polys(controller, delay_frames)
    ivs, _ = _stable_intervals(lp)
    return _max_stable(ivs)[1] * lp.gain


# ------------------------------------------------------------------ robust gains


def _forbidden_intervals(lp: _LoopPolys, s_max: float) -> list[tuple[float, float]]:
    """Gain scales k for which |1 + k·L₁(e^{jω})| ≤ 1/s_max at some ω."""
    r2 = (1.0 / s_max) ** 2

    def kpm(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a, b = lp.ab(w)
        ok = np.abs(a) > 1e-12 * np.maximum(1.0, np.abs(b))
        lv = np.where(ok, b / np.where(ok, a, 1.0), 0.0)
        re = lv.real
        m2 = np.abs(lv) ** 2
        disc = re**2 - m2 * (1.0 - r2)
        valid = ok & (re < 0) & (disc >= 0)
        sq = np.sqrt(np.where(valid, disc, 0.0))
        m2s = np.where(valid, m2, 1.0)
        km = np.where(valid, (-re - sq) / m2s, np.inf)
        kp = np.where(valid, (-re + sq) / m2s, -np.inf)
        return km, kp

    w = _omega_grid()
    km, kp = kpm(w)
    mask = np.isfinite(km)
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(int), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    n = w.size
    out = []
    for s0, s1 in zip(starts, stops, strict=True):
        i = int(s0) + int(np.argmin(km[s0:s1]))
        lo_v, _ = _refine_max(
            lambda x: -kpm(x)[0], w[max(i - 1, 0)], w[min(i + 1, n - 1)], -km[i], w[i]
        )
        i = int(s0) + int(np.argmax(kp[s0:s1]))
        hi_v, _ = _refine_max(
            lambda x: kpm(x)[1], w[max(i - 1, 0)], w[min(i + 1, n - 1)], kp[i], w[i]
        )
        out.append((-lo_v, hi_v))
    return _merge(out)


def _robust_intervals(lp: _LoopPolys, s_max: float) -> list[tuple[float, float]]:
    edges = [0.0]
    for lo, hi in _forbidden_intervals(lp, s_max):
        edges.extend([lo, hi])
    edges.append(math.inf)
    allowed = [(edges[i], edges[i + 1]) for i in range(0, len(edges), 2)]
    # Inside an allowed interval k·L₁ never reaches −1: stability is constant there.
    return [(lo, hi) for lo, hi in allowed if hi > lo and lp.stable(_test_point(lo, hi))]


def robust_gain_intervals(
    controller: TransferFunction,
    delay_frames: float,
    s_max: float = ESO_SENSITIVITY_LIMIT,
) -> tuple[tuple[float, float], ...]:
    """Every interval of controller gains giving a stable loop with ‖S‖∞ < ``s_max``."""
    if not s_max > 1.0:
        raise ValueError(f"s_max must exceed 1 (|S| → 1 at high frequency), got {s_max!r}")
    lp = _polys(controller, delay_frames)
    return tuple((lo * lp.gain, hi * lp.gain) for lo, hi in _robust_intervals(lp, s_max))


# ------------------------------------------------------------------ margins, bandwidth


def _phase_margin(lp: _LoopPolys, k: float) -> tuple[float, float]:
    def f(w: np.ndarray) -> np.ndarray:
        a, b = lp.ab(w)
        return k * np.abs(b) - np.abs(a)

    w = _omega_grid()
    v = f(w)
    idx = np.flatnonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)
    roots = np.concatenate([_bisect(f, w[idx], w[idx + 1]), w[v == 0.0]])
    if roots.size == 0:
        return math.inf, math.nan
    a, b = lp.ab(roots)
    ang = np.degrees(np.angle(k * b / a))
    pm = 180.0 + ang
    pm = np.where(pm > 180.0, pm - 360.0, pm)
    i = int(np.argmin(pm))
    return float(pm[i]), float(roots[i])


def _bandwidth(lp: _LoopPolys, k: float) -> float:
    """ω of the −3 dB rejection bandwidth (module docstring); NaN if unstable."""
    if not lp.stable(k):
        return math.nan
    target = 1.0 / math.sqrt(2.0)

    def f(w: np.ndarray) -> np.ndarray:
        a, b = lp.ab(w)
        return np.abs(a / (a + k * b)) - target

    w = _omega_grid()
    v = f(w)
    above = np.flatnonzero(v >= 0)
    if above.size == 0:
        return math.nan
    i = int(above[0])
    if i == 0:
        return 0.0
    return float(_bisect(f, w[i - 1 : i], w[i : i + 1])[0])


def rejection_bandwidth_hz(
    controller: TransferFunction, delay_frames: float, rate_hz: float
) -> float:
    """The −3 dB rejection bandwidth (module docstring) in Hz; NaN for an unstable loop."""
    w = _bandwidth(_polys(controller, delay_frames), 1.0)
    return w * rate_hz / (2.0 * np.pi)


# ------------------------------------------------------------------ noise variance


def noise_variance_gain(
    controller: TransferFunction, delay_frames: float, gain_scale: float = 1.0
) -> float:
    """‖N‖₂² = (1/2π)∫|N(e^{jω})|² dω = Σₖ nₖ² (nₖ: impulse response of N): the variance
    of the applied correction per unit variance of white measurement noise; +∞ when the
    loop is unstable. Exact, from the discrete Lyapunov equation of a state-space
    realisation of N."""
    import scipy.linalg as sla
    from scipy.signal import tf2ss

    lp = _polys(controller, delay_frames)
    if not lp.stable(gain_scale):
        return math.inf
    num = gain_scale * lp.B
    den = lp.char_poly(gain_scale)
    n = max(num.size, den.size)
    b = np.zeros(n)
    a = np.zeros(n)
    b[: num.size] = num
    a[: den.size] = den
    if n == 1:
        return float((b[0] / a[0]) ** 2)
    import warnings

    with warnings.catch_warnings():  # leading zeros of b (the delay) are stripped: fine
        warnings.simplefilter("ignore")
        am, bm, cm, dm = tf2ss(b, a)  # z⁻¹ coefficients padded to one length: proper in z
    p = sla.solve_discrete_lyapunov(am, bm @ bm.T)
    return float((cm @ p @ cm.T + dm @ dm.T)[0, 0])


# ------------------------------------------------------------------ the summary


@dataclass(frozen=True)
class LoopAnalysis:
    """Every figure of one loop; units in the names, gains in the controller's units.

    ``lower_gain_margin_db`` is −∞ when the stable interval extends down to zero gain;
    ``phase_margin_deg`` +∞ when |L| never reaches 1; the robust interval is NaN when the
    nominal gain is not robust. :meth:`to_dict` turns non-finite values into ``None``.
    """

    rate_hz: float
    delay_frames: float
    gain: float
    stable: bool
    sensitivity_peak: float
    sensitivity_peak_db: float
    sensitivity_peak_frequency_hz: float
    noise_peak: float
    noise_peak_frequency_hz: float
    noise_variance_gain: float
    gain_margin_factor: float
    gain_margin_db: float
    lower_gain_margin_db: float
    phase_crossover_frequency_hz: float
    phase_margin_deg: float
    gain_crossover_frequency_hz: float
    rejection_bandwidth_hz: float
    max_stable_gain: float
    min_stable_gain: float
    sensitivity_limit: float
    robust_gain_min: float
    robust_gain_max: float
    robust_gain_intervals: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "robust_gain_intervals":
                v = tuple((float(lo), float(hi)) for lo, hi in v)
            elif f.name == "stable":
                v = bool(v)
            else:
                v = float(v)
            object.__setattr__(self, f.name, v)

    def to_dict(self) -> dict:
        """A JSON-ready dict (non-finite floats become ``None``)."""

        def clean(v):
            if isinstance(v, float):
                return v if math.isfinite(v) else None
            if isinstance(v, (tuple, list)):
                return [clean(x) for x in v]
            return v

        return {k: clean(v) for k, v in asdict(self).items()}


def _db(x: float) -> float:
    if x == 0.0:
        return -math.inf
    return 20.0 * math.log10(x) if math.isfinite(x) else x


def analyze(
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    s_max: float = ESO_SENSITIVITY_LIMIT,
) -> LoopAnalysis:
    """All the figures of the loop C·z⁻ᵈ sampled at ``rate_hz``."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    lp = _polys(controller, delay_frames)
    to_hz = rate_hz / (2.0 * np.pi)
    g = lp.gain
    stable = lp.stable(1.0)
    s_peak, s_w = _peak(lp, 1.0, "s")
    n_peak, n_w = _peak(lp, 1.0, "n")
    ivs, omega = _stable_intervals(lp)
    k_lo, k_hi = _max_stable(ivs)
    w_pc = omega.get(k_hi, math.nan) if math.isfinite(k_hi) else math.nan
    pm, w_gc = _phase_margin(lp, 1.0)
    robust = _robust_intervals(lp, s_max)
    r_iv = _containing(robust, 1.0)
    r_lo, r_hi = r_iv if r_iv is not None else (math.nan, math.nan)
    return LoopAnalysis(
        rate_hz=float(rate_hz),
        delay_frames=float(delay_frames),
        gain=g,
        stable=stable,
        sensitivity_peak=s_peak,
        sensitivity_peak_db=_db(s_peak),
        sensitivity_peak_frequency_hz=s_w * to_hz,
        noise_peak=n_peak,
        noise_peak_frequency_hz=n_w * to_hz,
        noise_variance_gain=noise_variance_gain(controller, delay_frames),
        gain_margin_factor=k_hi,
        gain_margin_db=_db(k_hi),
        lower_gain_margin_db=_db(k_lo),
        phase_crossover_frequency_hz=w_pc * to_hz,
        phase_margin_deg=pm,
        gain_crossover_frequency_hz=w_gc * to_hz,
        rejection_bandwidth_hz=_bandwidth(lp, 1.0) * to_hz,
        max_stable_gain=k_hi * g,
        min_stable_gain=k_lo * g,
        sensitivity_limit=s_max,
        robust_gain_min=r_lo * g,
        robust_gain_max=r_hi * g,
        robust_gain_intervals=tuple((lo * g, hi * g) for lo, hi in robust),
    )


def frequency_responses(
    controller: TransferFunction,
    delay_frames: float,
    rate_hz: float,
    freq_hz: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Complex L, S and N on ``freq_hz`` (default: the analysis grid, 0 … fs/2).

    At f = 0 an integrating controller gives L = ∞, S = 0, N = 1 exactly (S and N are
    evaluated as A/(A + B) and B/(A + B), never through L).
    """
    lp = _polys(controller, delay_frames)
    f = frequency_grid_hz(rate_hz) if freq_hz is None else np.asarray(freq_hz, dtype=float)
    a, b = lp.ab(2.0 * np.pi * f / rate_hz)
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(a != 0, b / np.where(a != 0, a, 1.0), np.inf)
    return {"freq_hz": f, "open_loop": lo, "rejection": a / (a + b), "noise": b / (a + b)}
