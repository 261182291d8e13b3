"""Temporal controllers and closed-loop transfer-function analysis.

* :mod:`~morfeo_calib.control.transfer` — transfer functions in z⁻¹, integrator, IIR,
  pure-delay plant, controllers from the configuration;
* :mod:`~morfeo_calib.control.analysis` — S, N, ‖S‖∞, margins, bandwidth, stable and
  robust (‖S‖∞ < 2) gains, noise variance gain;
* :mod:`~morfeo_calib.control.multivariable` — the loop matrix of the products,
  diagonalised: per-mode loop gains, ‖S‖∞ and stability;
* :mod:`~morfeo_calib.control.adapters` — the configured loops (the only module here that
  reads the configuration models);
* :mod:`~morfeo_calib.control.simulate` — time-domain closed-loop simulation;
* :mod:`~morfeo_calib.control.filters` — vectorised filter stepper, closing gain ramp,
  POLC steady state (seed Appendix C).
"""

from morfeo_calib.control.analysis import (
    ESO_SENSITIVITY_LIMIT,
    LoopAnalysis,
    analyze,
    max_stable_gain,
    robust_gain_intervals,
    sensitivity_peak,
)
from morfeo_calib.control.transfer import (
    TransferFunction,
    delay,
    iir,
    integrator,
)

_ADAPTERS = ("analyze_loop", "analyze_loops", "from_controller")


def __getattr__(name: str):
    # The configuration adapters (:mod:`morfeo_calib.control.adapters`) are imported on
    # first use: importing the control maths must not import the configuration models.
    if name in _ADAPTERS:
        from morfeo_calib.control import adapters

        return getattr(adapters, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ESO_SENSITIVITY_LIMIT",
    "LoopAnalysis",
    "TransferFunction",
    "analyze",
    "analyze_loop",
    "analyze_loops",
    "delay",
    "from_controller",
    "iir",
    "integrator",
    "max_stable_gain",
    "robust_gain_intervals",
    "sensitivity_peak",
]
