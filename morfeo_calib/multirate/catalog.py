"""The multirate look-up table as the RTC sees it: loaded from the product catalog.

Every ``multirate_lut`` product holds the reconstructor of one (loop, validity pattern);
:func:`lut_from_store` gathers all the patterns of one loop into a
:class:`~morfeo_calib.multirate.lut.ReconstructorLUT` whose ``select(validity)`` picks,
each fast cycle, the matrix for the sensors that delivered a frame. The 10× rule was
applied when the products were built, so the selector looks the raw validity up.
"""

from __future__ import annotations

from morfeo_calib.errors import ProductNotFoundError
from morfeo_calib.multirate.lut import ReconstructorLUT, all_patterns
from morfeo_calib.products.store import Store


def lut_from_store(store: Store, loop: str, n_sensors: int) -> ReconstructorLUT:
    """Every pattern of ``loop`` (``lo`` | ``ref``) from ``store``; a missing one is an error."""
    mats, observed = {}, {}
    for p in all_patterns(n_sensors):
        try:
            entry = store.lookup("multirate_lut", {"loop": loop, "validity": list(p)})
        except ProductNotFoundError as exc:
            raise ProductNotFoundError(
                f"the {loop} look-up table has no matrix for validity {list(p)}: {exc}"
            ) from None
        prod = store.read(entry.key)
        mats[p] = prod.datasets["R"].data
        observed[p] = tuple(int(k) for k in prod.datasets["observed"].data)
    first = next(iter(mats.values()))
    # rates_hz=None: the stored matrices already include the 10× rule.
    return ReconstructorLUT(first.shape[0], first.shape[1], mats, observed)
