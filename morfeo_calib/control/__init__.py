"""Temporal controllers and closed-loop transfer-function analysis.

* :mod:`~morfeo_calib.control.transfer` — transfer functions in z⁻¹, integrator, IIR,
  pure-delay plant, controllers from the configuration;
* :mod:`~morfeo_calib.control.analysis` — S, N, ‖S‖∞, margins, bandwidth, stable and
  robust (‖S‖∞ < 2) gains;
* :mod:`~morfeo_calib.control.simulate` — time-domain closed-loop simulation;
* :mod:`~morfeo_calib.control.filters` — vectorised filter stepper, closing gain ramp,
  POLC steady state (seed Appendix C).
"""

from morfeo_calib.control.analysis import (
    ESO_SENSITIVITY_LIMIT,
    LoopAnalysis,
    analyze,
    analyze_loop,
    analyze_loops,
    max_stable_gain,
    robust_gain_intervals,
    sensitivity_peak,
)
from morfeo_calib.control.transfer import (
    TransferFunction,
    delay,
    from_controller,
    iir,
    integrator,
)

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
