"""Disturbances only the LGS see, for the gate's closed loop (seed: split tomography).

* **Uplink tip-tilt jitter**: each LGS spot wanders on the sky with the jitter of its
  launch path; its WFS sees a global tip/tilt that the science path does not. Modelled as
  white noise, independent per LGS and axis, of RMS ``jitter_rms_rad`` [rad] per frame,
  added to the LGS frames through the runner's own tip and tilt slope signatures
  (:func:`~morfeo_calib.runner.algebraic_checks.runner_ttf_signatures`).
* **Differential sodium altitude**: the mean sodium altitude seen by each LGS drifts
  differently (the beams cross different parts of the layer). A linear ramp that reaches
  ``sodium_differential_m`` [m, vertical] between the extreme LGS at the end of the run:
  LGS ``i`` of ``n`` at ``(i/(n − 1) − ½)·Δh·t/T``; the runner's SH model turns it into
  the focus ``−δH r²/(2H²)`` of a range error ``δH = δh·airmass``. At 30° elevation,
  10 m of differential altitude is ≈ 20 nm RMS of focus between the extreme LGS (seed).

Both must be filtered by ``F_TTF`` inside ``Mc``: with a correct command matrix they leave
the science residual unchanged; a command matrix without ``F_TTF`` drives them onto the
DMs (tomographic errors across the field).
"""

from __future__ import annotations

import numpy as np

from morfeo_calib.runner.physical_model import PhysicalModel
from morfeo_calib.units import ARCSEC


class LGSDisturbance:
    """``lgs_disturbance(k)`` for :func:`~morfeo_calib.runner.loop.run_loop` (module
    docstring): sets each LGS's sodium altitude error for frame ``k`` and returns the
    jitter slopes [rad] of the stacked LGS slope vector."""

    def __init__(
        self,
        pm: PhysicalModel,
        steps: int,
        *,
        jitter_rms_arcsec: float,
        sodium_differential_m: float,
        seed: int = 0,
    ) -> None:
        from morfeo_calib.runner.algebraic_checks import runner_ttf_signatures

        self.pm = pm
        self.steps = max(int(steps), 1)
        self.lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
        rows = np.concatenate(
            [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in self.lgs]
        )
        self.signatures = [runner_ttf_signatures(pm, n)[rows][:, :2] for n in self.lgs]
        self.jitter_rad = float(jitter_rms_arcsec) * ARCSEC
        self.sodium_m = float(sodium_differential_m)
        n = len(self.lgs)
        self.weights = np.linspace(-0.5, 0.5, n) if n > 1 else np.zeros(n)
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1A5]))

    def altitude_errors_m(self, k: int) -> dict[str, float]:
        """Each LGS's vertical sodium altitude error [m] at frame ``k``."""
        f = min(k / self.steps, 1.0)
        return {
            n: float(w * self.sodium_m * f) for n, w in zip(self.lgs, self.weights, strict=True)
        }

    def __call__(self, k: int) -> np.ndarray | None:
        if self.sodium_m:
            self.pm.set_sodium_altitude_error(self.altitude_errors_m(k))
        if not self.jitter_rad:
            return None
        out = np.zeros(self.signatures[0].shape[0])  # ≥ 1 LGS (the rows above)
        for sig in self.signatures:
            out = out + sig @ (self.jitter_rad * self.rng.standard_normal(2))
        return out
