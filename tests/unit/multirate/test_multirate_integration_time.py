"""Integration-time tables (seed Tables 2 and 3) and the HO-cycle rule."""

from __future__ import annotations

import pytest

from morfeo_calib.errors import MorfeoError
from morfeo_calib.multirate.integration_time import (
    IntegrationTimeError,
    check_commensurate,
    lo_integration_time_s,
    ref_integration_time_s,
)

LO_FULL_MS = {14: 1, 15: 1, 16: 2, 17: 2, 18: 4, 19: 4, 20: 6}
LO_2X2_MS = {14: 1, 15: 2, 16: 2, 17: 4, 18: 4, 19: 6, 20: 8}
REF_MS = {17: 10, 18: 12, 19: 24, 20: 50, 21: 72}


@pytest.mark.parametrize(("mag", "ms"), LO_FULL_MS.items())
def test_lo_full_aperture_table(mag, ms):
    assert lo_integration_time_s(mag) == pytest.approx(ms * 1e-3)


@pytest.mark.parametrize(("mag", "ms"), LO_2X2_MS.items())
def test_lo_2x2_table(mag, ms):
    assert lo_integration_time_s(mag, aperture="2x2") == pytest.approx(ms * 1e-3)


@pytest.mark.parametrize(("mag", "ms"), REF_MS.items())
def test_ref_table(mag, ms):
    assert ref_integration_time_s(mag) == pytest.approx(ms * 1e-3)


def test_between_columns_takes_the_next_fainter_column_and_bright_stars_the_first():
    assert lo_integration_time_s(17.2) == pytest.approx(4e-3)  # → H = 18 column
    assert lo_integration_time_s(14.5, aperture="2x2") == pytest.approx(2e-3)  # → 15
    assert lo_integration_time_s(9.0) == pytest.approx(1e-3)  # ≤ 14
    assert ref_integration_time_s(19.01) == pytest.approx(50e-3)  # → R = 20
    assert ref_integration_time_s(12.0) == pytest.approx(10e-3)  # ≤ 17


def test_fainter_than_the_table_is_a_clear_error():
    with pytest.raises(IntegrationTimeError, match="fainter than the faintest"):
        lo_integration_time_s(20.3)
    with pytest.raises(IntegrationTimeError, match="R = 21.5"):
        ref_integration_time_s(21.5)
    with pytest.raises(IntegrationTimeError):
        lo_integration_time_s(float("nan"))
    with pytest.raises(IntegrationTimeError, match="aperture"):
        lo_integration_time_s(15, aperture="3x3")
    assert issubclass(IntegrationTimeError, MorfeoError)


def test_every_table_entry_is_commensurate_with_the_2ms_cycle_but_not_with_others():
    for mag in LO_FULL_MS:
        check_commensurate(lo_integration_time_s(mag), 2e-3)
        check_commensurate(lo_integration_time_s(mag, "2x2"), 2e-3)
    for mag in REF_MS:
        check_commensurate(ref_integration_time_s(mag), 2e-3)
    # An HO loop at 600 Hz: 1 ms is neither a multiple nor a sub-multiple of 1.667 ms.
    with pytest.raises(IntegrationTimeError, match="sub-multiple"):
        lo_integration_time_s(14, ho_cycle_s=1 / 600)
    with pytest.raises(IntegrationTimeError, match="sub-multiple"):
        ref_integration_time_s(18, ho_cycle_s=5e-3)  # 12 ms vs 5 ms
    assert ref_integration_time_s(17, ho_cycle_s=5e-3) == pytest.approx(10e-3)
