"""Split tomography: the tip-tilt-focus filter ``F_TTF`` of the LGS slopes (seed Eq. comm_mat).

For each LGS WFS the slope signatures of global tip, tilt and focus are built
analytically from the subaperture centres ``(x_i, y_i)`` [m] (in the frame of the slopes,
origin on the pupil centre); per WFS slopes are x-all then y-all:

* tip   → x slopes 1, y slopes 0;
* tilt  → x slopes 0, y slopes 1;
* focus → x slopes ``x_i``, y slopes ``y_i`` (the gradient of ``r²/2``).

These are exact for geometric (subaperture-averaged gradient) slopes, since the gradient
of a quadratic is linear and its average over a square is its value at the centre. With
``A`` (2n × 3) the signatures and ``U`` an orthonormal basis of their span (QR),
``F = I − U Uᵀ`` is the orthogonal projector onto the complement; it is applied as
``s − U (Uᵀ s)`` and never formed (39k × 39k at full scale).

The removed signals ``c = (AᵀA)⁻¹ Aᵀ s`` are tip and tilt [rad of wavefront tilt] and the
focus curvature [rad/m]; :meth:`TTFFilter.removed_zernike` converts them to Noll Zernike
amplitudes [m RMS] over a pupil of radius ``R``: ``a₂ = c_tip R/2``, ``a₃ = c_tilt R/2``,
``a₄ = c_focus R²/(4√3)`` (for ``Z₂ = 2ρ cos θ``, ``Z₃ = 2ρ sin θ``, ``Z₄ = √3(2ρ² − 1)``).
They drive the jitter mirrors (tip-tilt) and the LGS WFS focus stages (focus).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def ttf_signatures(centres_m: np.ndarray) -> np.ndarray:
    """The (2n, 3) slope signatures of tip, tilt and focus for subaperture centres (n, 2)."""
    c = np.asarray(centres_m, dtype=float)
    n = c.shape[0]
    a = np.zeros((2 * n, 3))
    a[:n, 0] = 1.0
    a[n:, 1] = 1.0
    a[:n, 2] = c[:, 0]
    a[n:, 2] = c[:, 1]
    return a


@dataclass(frozen=True)
class TTFSegment:
    """One LGS WFS inside the stacked slope vector: ``offset`` and its signatures."""

    offset: int
    signatures: np.ndarray  # (2n, 3)

    @property
    def size(self) -> int:
        return self.signatures.shape[0]

    @property
    def slice(self) -> slice:
        return slice(self.offset, self.offset + self.size)


class TTFFilter:
    """``F_TTF`` on a stacked slope vector of length ``n_slopes``.

    Slopes outside every segment (e.g. of non-LGS sensors) pass unchanged. Segments must
    not overlap.
    """

    def __init__(self, segments: Sequence[TTFSegment], n_slopes: int):
        self.segments = tuple(sorted(segments, key=lambda s: s.offset))
        self.n_slopes = int(n_slopes)
        end = 0
        for s in self.segments:
            if s.offset < end or s.offset + s.size > self.n_slopes:
                raise ValueError("TTF segments overlap or exceed the slope vector")
            end = s.offset + s.size
        self._u = []
        self._pinv = []
        for s in self.segments:
            q, r = np.linalg.qr(s.signatures)
            if np.min(np.abs(np.diag(r))) < 1e-12 * np.max(np.abs(np.diag(r))):
                raise ValueError("tip, tilt and focus signatures are degenerate")
            self._u.append(q)
            self._pinv.append(np.linalg.solve(r, q.T))  # (AᵀA)⁻¹Aᵀ = R⁻¹Qᵀ

    @classmethod
    def from_centres(
        cls,
        centres: Sequence[np.ndarray],
        n_slopes: int | None = None,
        offsets: Sequence[int] | None = None,
    ) -> TTFFilter:
        """One segment per centre array; default offsets pack the WFS back to back."""
        sizes = [2 * np.asarray(c).shape[0] for c in centres]
        if offsets is None:
            offsets = np.cumsum([0] + sizes[:-1]).tolist()
        n = int(sum(sizes)) if n_slopes is None else n_slopes
        return cls(
            [TTFSegment(int(o), ttf_signatures(c)) for o, c in zip(offsets, centres, strict=True)],
            n,
        )

    def removed_matrix(self) -> np.ndarray:
        """``(AᵀA)⁻¹Aᵀ`` per segment, stacked: (3·n_segments, n_slopes) — slopes to the
        removed (tip [rad], tilt [rad], focus curvature [rad/m]) of each segment."""
        m = np.zeros((3 * len(self.segments), self.n_slopes))
        for k, (s, pinv) in enumerate(zip(self.segments, self._pinv, strict=True)):
            m[3 * k : 3 * k + 3, s.slice] = pinv
        return m

    def basis(self) -> np.ndarray:
        """The low-rank factor ``U`` (n_slopes, 3·n_segments): ``F = I − U Uᵀ``."""
        u = np.zeros((self.n_slopes, 3 * len(self.segments)))
        for k, (s, q) in enumerate(zip(self.segments, self._u, strict=True)):
            u[s.slice, 3 * k : 3 * k + 3] = q
        return u

    def apply(self, s: np.ndarray, overwrite: bool = False) -> np.ndarray:
        """``F s`` for ``s`` with slopes along axis 0 (vector or matrix)."""
        out = s if overwrite else np.array(s, copy=True)
        if out.shape[0] != self.n_slopes:
            raise ValueError(f"{out.shape[0]} slopes, filter has {self.n_slopes}")
        for seg, q in zip(self.segments, self._u, strict=True):
            blk = out[seg.slice]
            qd = q.astype(out.dtype, copy=False)  # no float64 temporaries for float32 data
            blk -= qd @ (qd.T @ blk)
        return out

    def apply_right(self, m: np.ndarray, overwrite: bool = False) -> np.ndarray:
        """``M F`` for ``M`` with slopes along axis 1 (e.g. a command matrix)."""
        out = m if overwrite else np.array(m, copy=True)
        if out.shape[-1] != self.n_slopes:
            raise ValueError(f"{out.shape[-1]} slopes, filter has {self.n_slopes}")
        for seg, q in zip(self.segments, self._u, strict=True):
            blk = out[..., seg.slice]
            qd = q.astype(out.dtype, copy=False)
            blk -= (blk @ qd) @ qd.T
        return out

    def removed(self, s: np.ndarray) -> np.ndarray:
        """Removed (tip [rad], tilt [rad], focus curvature [rad/m]) per segment.

        Shape (n_segments, 3) for a vector ``s``, (n_segments, 3, k) for k columns.
        """
        return np.stack(
            [p @ s[seg.slice] for seg, p in zip(self.segments, self._pinv, strict=True)]
        )

    def removed_zernike(self, s: np.ndarray, radius_m: float) -> np.ndarray:
        """Removed Noll Z₂, Z₃, Z₄ amplitudes [m RMS] over a pupil of ``radius_m``."""
        c = self.removed(s)
        scale = np.array([radius_m / 2.0, radius_m / 2.0, radius_m**2 / (4.0 * np.sqrt(3.0))])
        return c * scale.reshape((1, 3) + (1,) * (c.ndim - 2))


def lgs_ttf_filter(cfg, centroids: Sequence[np.ndarray] | None = None) -> TTFFilter:
    """``F_TTF`` for the stacked slopes of the configured LGS WFS (config order).

    Slopes are measured along the lenslet axes, so the focus signature uses positions in
    the lenslet frame. ``centroids`` (one (n_valid, 2) array per LGS WFS) are the
    centroids of the illuminated part of each subaperture — for a partially lit
    subaperture the mean gradient of r²/2 is the centroid of the lit part, not the
    lenslet centre; the interaction product stores them. Without them, the lenslet
    centres are used (exact for fully lit subapertures).
    """
    from morfeo_calib.config import derived

    if centroids is not None:
        return TTFFilter.from_centres([np.asarray(c, dtype=float) for c in centroids])
    centres = []
    for w in cfg.wfs:
        if w.kind != "lgs":
            continue
        xx, yy = derived.lenslet_grid(cfg, w).centres_local()
        valid = derived.valid_subaperture_map(cfg, w)
        centres.append(np.column_stack([xx[valid], yy[valid]]))
    return TTFFilter.from_centres(centres)
