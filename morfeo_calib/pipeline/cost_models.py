"""Cost models shared by the stages' estimates (``build --dry-run``, the memory check):
peak bytes held and floating-point operations of the linear algebra a stage does, from
the sizes of its matrices. Rough by design (the dominant terms), never zero for a stage
that computes something.
"""

from __future__ import annotations

#: Samples of a quarter-pitch grid per actuator (a plane of ``n`` actuators on a pitch
#: grid is sampled at ``pitch / 4``: 16 samples per actuator cell).
SAMPLES_PER_ACTUATOR = 16
#: Actuators an influence function reaches per sample (sparse influence matrices).
ACTUATORS_PER_SAMPLE = 50


def plane_fit(n_act: int, n_maps: int) -> tuple[float, float]:
    """(bytes, flops) of the weighted least-squares fit of ``n_maps`` maps sampled on a
    quarter-pitch grid onto ``n_act`` actuators (sparse influence): the sparse influence
    samples, the maps, the dense normal matrix and its Cholesky solve."""
    pts = SAMPLES_PER_ACTUATOR * n_act
    k = ACTUATORS_PER_SAMPLE
    memory = 12.0 * k * pts + 8.0 * (pts * n_maps + n_act * n_act + n_act * n_maps)
    flops = pts * k * k + 2.0 * pts * k * n_maps + n_act**3 / 3 + 2.0 * n_act * n_act * n_maps
    return memory, flops


def least_squares(rows: int, cols: int, item: int = 8) -> tuple[float, float]:
    """(bytes, flops) of a weighted least-squares / MMSE reconstructor of a ``rows × cols``
    interaction (``cols`` unknowns): the matrix, its normal matrix, the Cholesky factor
    and the ``cols × rows`` result."""
    memory = float(item * (2 * rows * cols + cols * cols))
    flops = float(rows * cols * cols + cols**3 / 3 + 2 * cols * cols * rows)
    return memory, flops
