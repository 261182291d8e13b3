"""Validity-pattern look-up tables of reduced reconstructors (LO and Ref loops).

Conventions. ``d[slope, mode]`` is the stacked interaction matrix of ``N`` sensors in
config order; ``slices[k]`` the rows of sensor ``k``. A *validity pattern* is a tuple of
``N`` bools in config order (True: the sensor delivered a frame this cycle). Every
non-empty pattern (``2^N − 1`` of them) gets one matrix ``R[mode, slope]`` of the *full*
shape ``(n_modes, n_slopes)``: columns of absent sensors are zero, and rows of modes the
present sensors cannot observe are exactly zero, so the controller never acts on them.

Observable modes of a pattern (:func:`observable_modes`): modes are visited in a priority
order and one is kept when its (weighted) column has a part orthogonal to the columns
already kept of at least ``rtol`` of its own norm; the kept set is then estimated by
weighted least squares ``R_o = (D_oᵀ W D_o)⁻¹ D_oᵀ W`` (``W``: slope weights, e.g. inverse
noise variances). Noise-free, ``R D_o = I`` on the kept modes.

Degenerate modes (``groups``: e.g. the clusters of equal KL variances,
:func:`morfeo_calib.modes.canonical.clusters`) are kept or dropped **whole**, at the
priority of their first member: with ``C`` the group's weighted columns and ``N`` their
part orthogonal to the columns already kept, the group is kept when every combination
``u`` of its modes has at least ``rtol`` of its signal new, ``min_u ‖N u‖/‖C u‖ ≥ rtol``
(the smallest singular value of ``N T⁻¹``, ``C = Q T``; for one mode the rule above). A
rotation inside the group (``C → C U``, which an eigen-solver may return) changes neither
this test nor the span of the kept modes, so the selection does not depend on it; a
mode-by-mode test would keep a different member of a pair. A group whose columns are
linearly dependent (a combination invisible) is dropped.

Multi-rate rule (:func:`fast_pattern`, used by :meth:`ReconstructorLUT.select`): among the
sensors valid this cycle, one whose frame rate is *strictly below* ``1/max_ratio``
(default 1/10) of the fastest valid sensor's rate is removed from the pattern used for the
fast modal reconstruction; its measurements still enter the tip-tilt DC average
(:func:`dc_weights`), which is taken over *all* valid sensors.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Pattern = tuple[bool, ...]


def all_patterns(n: int) -> list[Pattern]:
    """The ``2^n − 1`` non-empty validity patterns, in lexicographic order (True first)."""
    return [p for p in itertools.product((True, False), repeat=n) if any(p)]


def _rows(slices: Sequence[slice], pattern: Pattern) -> np.ndarray:
    if len(pattern) != len(slices):
        raise ValueError(f"pattern has {len(pattern)} entries for {len(slices)} sensors")
    idx = [np.arange(s.start, s.stop) for s, v in zip(slices, pattern, strict=True) if v]
    return np.concatenate(idx) if idx else np.zeros(0, dtype=int)


def observable_modes(
    d: np.ndarray,
    weights: np.ndarray | None = None,
    priority: Sequence[int] | None = None,
    rtol: float = 1e-6,
    groups: Sequence[Sequence[int]] | None = None,
) -> tuple[int, ...]:
    """Mode indices (sorted) kept by the greedy rank test of the module docstring, each of
    ``groups`` (disjoint index sets; the other modes are groups of one) kept or dropped
    whole."""
    d = np.asarray(d, dtype=float)
    sw = np.ones(d.shape[0]) if weights is None else np.sqrt(np.asarray(weights, dtype=float))
    dw = d * sw[:, None]
    order = range(d.shape[1]) if priority is None else priority
    group_of: dict[int, tuple[int, ...]] = {}
    for g in groups or ():
        members = tuple(int(j) for j in g)
        for j in members:
            if j in group_of:
                raise ValueError(f"mode {j} is in two groups")
            group_of[j] = members
    q = np.zeros((d.shape[0], 0))
    kept: list[int] = []
    seen: set[int] = set()
    for j in order:
        if j in seen:
            continue
        members = group_of.get(int(j), (int(j),))
        seen.update(members)
        if len(members) == 1:
            c = dw[:, j]
            norm = np.linalg.norm(c)
            if norm == 0.0:
                continue
            r = c - q @ (q.T @ c)
            r = r - q @ (q.T @ r)  # re-orthogonalise
            nr = np.linalg.norm(r)
            if nr > rtol * norm:
                kept.append(int(j))
                q = np.column_stack([q, r / nr])
            continue
        c = dw[:, list(members)]
        t = np.linalg.qr(c)[1]
        diag = np.abs(np.diag(t))
        if diag.size < len(members) or diag.min() <= 1e-12 * max(diag.max(), 1e-300):
            continue  # a combination of the group is invisible (or no signal at all)
        r = c - q @ (q.T @ c)
        r = r - q @ (q.T @ r)
        new = np.linalg.svd(np.linalg.solve(t.T, r.T).T, compute_uv=False)
        if new.min() > rtol:
            kept.extend(members)
            q = np.column_stack([q, np.linalg.qr(r)[0]])
    return tuple(sorted(kept))


def reduced_reconstructor(
    d: np.ndarray,
    slices: Sequence[slice],
    pattern: Pattern,
    weights: np.ndarray | None = None,
    priority: Sequence[int] | None = None,
    rtol: float = 1e-6,
    groups: Sequence[Sequence[int]] | None = None,
) -> tuple[np.ndarray, tuple[int, ...]]:
    """``(R (n_modes, n_slopes), observed mode indices)`` for one validity pattern."""
    d = np.asarray(d, dtype=float)
    w = np.ones(d.shape[0]) if weights is None else np.asarray(weights, dtype=float)
    rows = _rows(slices, pattern)
    r = np.zeros((d.shape[1], d.shape[0]))
    if rows.size == 0:
        return r, ()
    obs = observable_modes(d[rows], w[rows], priority, rtol, groups)
    if not obs:
        return r, ()
    sw = np.sqrt(w[rows])
    cols = np.asarray(obs, dtype=int)
    do = d[np.ix_(rows, cols)] * sw[:, None]
    r[np.ix_(cols, rows)] = np.linalg.pinv(do) * sw[None, :]
    return r, obs


def fast_pattern(validity: Pattern, rates_hz: Sequence[float], max_ratio: float = 10.0) -> Pattern:
    """Validity with sensors slower than ``fastest valid / max_ratio`` removed."""
    rates = np.asarray(rates_hz, dtype=float)
    v = np.asarray(validity, dtype=bool)
    if v.shape != rates.shape:
        raise ValueError("validity and rates_hz must have one entry per sensor")
    if not v.any():
        return tuple(bool(x) for x in v)
    fastest = rates[v].max()
    return tuple(bool(x) for x in v & (rates >= fastest / max_ratio))


def dc_weights(
    validity: Pattern, variances: Sequence[float] | np.ndarray | None = None
) -> np.ndarray:
    """Per-sensor weights (sum 1) of the tip-tilt DC average over all valid sensors.

    ``variances``: each sensor's tip-tilt noise variance [rad²] (inverse-variance weights);
    ``None``: equal weights. Invalid sensors get 0. The DC tip-tilt is ``Σ_k w_k t_k`` of
    the sensors' line-of-sight tip-tilts ``t_k``.
    """
    v = np.asarray(validity, dtype=bool)
    var = np.ones(v.size) if variances is None else np.asarray(variances, dtype=float)
    w = np.where(v, 1.0 / var, 0.0)
    s = w.sum()
    if s == 0:
        raise ValueError("no valid sensor: no DC estimate")
    return w / s


@dataclass(frozen=True, eq=False)
class ReconstructorLUT:
    """One reconstructor per non-empty validity pattern (module docstring).

    ``matrices[pattern]`` is ``R[mode, slope]``; ``observed[pattern]`` its mode indices;
    ``rates_hz`` the sensors' frame rates (``None``: no multi-rate rule).
    """

    n_modes: int
    n_slopes: int
    matrices: dict[Pattern, np.ndarray]
    observed: dict[Pattern, tuple[int, ...]]
    rates_hz: tuple[float, ...] | None = None
    max_ratio: float = 10.0

    def effective_pattern(self, validity: Sequence[bool]) -> Pattern:
        v = tuple(bool(x) for x in validity)
        if self.rates_hz is None:
            return v
        return fast_pattern(v, self.rates_hz, self.max_ratio)

    def select(self, validity: Sequence[bool]) -> np.ndarray:
        """The matrix for this fast cycle's validity (zeros when no sensor is valid)."""
        p = self.effective_pattern(validity)
        if not any(p):
            return np.zeros((self.n_modes, self.n_slopes))
        return self.matrices[p]


def build_lut(
    d: np.ndarray,
    slices: Sequence[slice],
    weights: np.ndarray | None = None,
    priority: Sequence[int] | None = None,
    rtol: float = 1e-6,
    rates_hz: Sequence[float] | None = None,
    max_ratio: float = 10.0,
    groups: Sequence[Sequence[int]] | None = None,
) -> ReconstructorLUT:
    """Reduced reconstructors for every non-empty pattern of ``len(slices)`` sensors."""
    d = np.asarray(d, dtype=float)
    mats: dict[Pattern, np.ndarray] = {}
    obs: dict[Pattern, tuple[int, ...]] = {}
    for p in all_patterns(len(slices)):
        mats[p], obs[p] = reduced_reconstructor(d, slices, p, weights, priority, rtol, groups)
    rates = None if rates_hz is None else tuple(float(r) for r in rates_hz)
    return ReconstructorLUT(d.shape[1], d.shape[0], mats, obs, rates, max_ratio)
