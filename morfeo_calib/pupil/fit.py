"""Least-squares fit of a WFS's pupil registration from its subaperture flux map.

Seed Sec. "WFS Pupil Image Control": the pupil image on each lenslet array is monitored
from the flux of the subapertures at its edges. A :class:`FluxMap` holds the flux of
every lenslet of one WFS, ``flux[i, j]`` (row ``i`` along v, column ``j`` along u of the
lenslet grid, all ``n × n`` lenslets, lit or not; any unit, e.g. photo-electrons per
frame) and its 1σ noise ``std[i, j]`` (same unit, > 0).

Model (:func:`model_flux`): the flux of lenslet ``k`` is

    ``F_k = A · f_k(p) / det S(p)``

with ``f_k`` the exact fraction of the lenslet's area inside the imaged pupil (annulus
with central obstruction and spider vanes,
:func:`~morfeo_calib.sensors.pupil_flux.annulus_fraction`) for the registration ``p``
(:class:`~morfeo_calib.sensors.lenslets.PupilImage`: shift in subapertures along the
lenslet axes, magnification, anamorphosis; the lenslet rotation is the configuration's)
and ``A`` the flux of a fully lit lenslet at the nominal scale (a pupil image magnified
by ``S`` spreads the same light over ``det S`` times the area).

Fit: weighted least squares ``min Σ ((F_k − M_k)/σ_k)²`` over ``p`` (the ``parameters``
fitted, the others held at zero) and ``A``, by Levenberg–Marquardt with a central-
difference Jacobian of the closed-form model, started from the flux centroid (shift)
and the brightest lenslets (``A``). The reported covariance is ``(JᵀWJ)⁻¹`` at the
solution: the 1σ propagated from the stated noise. ``χ²/dof`` says whether the model
and the stated noise explain the map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from morfeo_calib.errors import MorfeoError
from morfeo_calib.optics.pupil import PupilGeometry
from morfeo_calib.sensors.lenslets import LensletGrid, PupilImage
from morfeo_calib.sensors.pupil_flux import annulus_fraction

#: The registration parameters a fit can estimate (names of :class:`PupilImage`).
PARAMETERS = PupilImage.parameter_names()

#: Central-difference steps of the Jacobian (subapertures for shifts, else 1).
_STEPS = {"shift_x": 1e-5, "shift_y": 1e-5}
_STEP = 1e-6


class BadFlux(MorfeoError):
    """A flux map that cannot be fitted (shape, non-finite or non-positive noise, no light)."""


@dataclass(frozen=True, eq=False)
class FluxMap:
    """Flux per lenslet of one WFS and its 1σ noise (module docstring for the layout)."""

    wfs: str
    flux: np.ndarray
    std: np.ndarray
    source: str = ""

    def check(self, n_subap: int) -> None:
        """Refuse a map that cannot be fitted, naming the WFS and the field."""
        for name in ("flux", "std"):
            a = np.asarray(getattr(self, name))
            if a.shape != (n_subap, n_subap):
                raise BadFlux(
                    f"{self.wfs}: {name} has shape {a.shape}, expected ({n_subap}, {n_subap}) "
                    "(one value per lenslet)"
                )
            if not np.all(np.isfinite(a)):
                bad = np.argwhere(~np.isfinite(a))[0]
                raise BadFlux(f"{self.wfs}: {name}[{bad[0]}, {bad[1]}] is not finite")
        std = np.asarray(self.std)
        if np.any(std <= 0):
            bad = np.argwhere(std <= 0)[0]
            raise BadFlux(f"{self.wfs}: std[{bad[0]}, {bad[1]}] = {std[tuple(bad)]:g} must be > 0")
        if not np.sum(np.asarray(self.flux)) > 0:
            raise BadFlux(f"{self.wfs}: flux has no light (sum ≤ 0)")


@dataclass(frozen=True, eq=False)
class PupilFit:
    """Outcome of :func:`fit_pupil` (units: shifts in subapertures, the rest 1; ``scale``
    in the flux map's unit)."""

    wfs: str
    image: PupilImage
    scale: float
    parameters: tuple[str, ...]
    covariance: np.ndarray  # over parameters + ("scale",)
    chi2_per_dof: float
    dof: int
    iterations: int
    converged: bool
    residual: np.ndarray  # (n, n) normalised residual (F − M)/σ

    @property
    def std(self) -> np.ndarray:
        """1σ of ``parameters`` (then of ``scale``)."""
        d = np.diag(self.covariance)
        return np.sqrt(np.where(d >= 0, d, np.inf))  # a non-positive variance: unknown

    def std_of(self, name: str) -> float:
        return float(self.std[self.parameters.index(name)]) if name in self.parameters else 0.0


def _image(values: dict[str, float]) -> PupilImage:
    return PupilImage(**{n: float(values.get(n, 0.0)) for n in PARAMETERS})


def model_flux(
    grid: LensletGrid, pupil: PupilGeometry, image: PupilImage, scale: float
) -> np.ndarray:
    """``A · f(p) / det S(p)`` (n, n) for the registration ``image`` on ``grid``'s lenslets
    (``grid.pupil_image`` is replaced; rotation and pitch are ``grid``'s)."""
    g = LensletGrid(grid.n, grid.diameter, grid.rotation, image)
    frac = annulus_fraction(g, pupil, spiders=True)
    return scale * frac / float(np.linalg.det(image.stretch()))


def initial_guess(flux: FluxMap, grid: LensletGrid) -> tuple[dict[str, float], float]:
    """Shift from the flux centroid (subapertures), ``A`` from the brightest lenslets."""
    f = np.clip(np.asarray(flux.flux, dtype=float), 0.0, None)
    uu, vv = grid.centres_local()
    tot = f.sum()
    sx = float((f * uu).sum() / tot / grid.pitch)
    sy = float((f * vv).sum() / tot / grid.pitch)
    top = np.sort(f.ravel())[::-1]
    scale = float(np.median(top[: max(1, top.size // 10)]))
    return {"shift_x": sx, "shift_y": sy}, max(scale, 1e-300)


def fit_pupil(
    flux: FluxMap,
    grid: LensletGrid,
    pupil: PupilGeometry,
    parameters: Sequence[str] = PARAMETERS,
    *,
    max_iterations: int = 50,
    tolerance: float = 1e-9,
) -> PupilFit:
    """Weighted least-squares registration of the pupil image (module docstring)."""
    params = tuple(parameters)
    unknown = [p for p in params if p not in PARAMETERS]
    if unknown or not params:
        raise BadFlux(f"parameters {list(params)}: each must be one of {list(PARAMETERS)}")
    flux.check(grid.n)
    if grid.n * grid.n <= len(params) + 1:
        raise BadFlux(
            f"{flux.wfs}: {grid.n}×{grid.n} lenslets cannot constrain {len(params)} "
            "registration parameters and the flux scale"
        )
    data = np.asarray(flux.flux, dtype=float).ravel()
    w = 1.0 / np.asarray(flux.std, dtype=float).ravel()
    start, scale = initial_guess(flux, grid)
    x = np.array([start.get(p, 0.0) for p in params] + [scale], dtype=float)

    def model(v: np.ndarray) -> np.ndarray:
        img = _image(dict(zip(params, v[:-1], strict=True)))
        return model_flux(grid, pupil, img, v[-1]).ravel()

    def jacobian(v: np.ndarray, m0: np.ndarray) -> np.ndarray:
        cols = []
        for i, p in enumerate(params):
            h = _STEPS.get(p, _STEP)
            e = np.zeros_like(v)
            e[i] = h
            cols.append((model(v + e) - model(v - e)) / (2.0 * h))
        cols.append(m0 / v[-1])  # linear in A
        return np.column_stack(cols)

    m = model(x)
    chi2 = float(np.sum(((data - m) * w) ** 2))
    lam = 1e-3
    converged = False
    iterations = 0
    for it in range(1, max_iterations + 1):
        iterations = it
        jw = jacobian(x, m) * w[:, None]
        rw = (data - m) * w
        normal = jw.T @ jw
        grad = jw.T @ rw
        improved = False
        for _ in range(12):  # damping up to 1e12× the start: a stationary point
            step = np.linalg.solve(normal + lam * np.diag(np.diag(normal)), grad)
            trial = x + step
            if not (np.all(np.isfinite(trial)) and trial[-1] > 0):
                lam *= 10.0
                continue
            m_t = model(trial)
            chi2_t = float(np.sum(((data - m_t) * w) ** 2))
            if chi2_t <= chi2:
                x, m, chi2 = trial, m_t, chi2_t
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        rel = np.abs(step[:-1]).max(initial=0.0) if improved else 0.0
        if not improved or (rel < tolerance and abs(step[-1]) < tolerance * x[-1]):
            converged = True
            break
    jw = jacobian(x, m) * w[:, None]
    try:
        cov = np.linalg.inv(jw.T @ jw)
    except np.linalg.LinAlgError:
        cov = np.full((len(x), len(x)), np.inf)
    dof = max(data.size - len(x), 1)
    return PupilFit(
        wfs=flux.wfs,
        image=_image(dict(zip(params, x[:-1], strict=True))),
        scale=float(x[-1]),
        parameters=params,
        covariance=cov,
        chi2_per_dof=chi2 / dof,
        dof=dof,
        iterations=iterations,
        converged=converged and bool(np.all(np.isfinite(cov))),
        residual=((data - m) * w).reshape(grid.n, grid.n),
    )


def shift_error_subap(a: PupilImage, b: PupilImage) -> float:
    """Distance [subapertures] between the pupil-centre positions of two registrations."""
    return math.hypot(a.shift_x - b.shift_x, a.shift_y - b.shift_y)
