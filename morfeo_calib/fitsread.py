"""Opening a FITS file a user hands over (measured matrices, a measured NCPA table).

astropy opens a truncated or corrupt FITS file lazily: it warns ("File may have been
truncated", "Header size is not multiple of 2880") and fails later, when the data are
touched, with a ``ValueError`` that names no file. :func:`open_fits` opens the file,
loads every HDU's header and data at once with astropy's warnings raised as errors, and
turns every failure into the caller's :class:`~morfeo_calib.errors.MorfeoError` class
naming the file (exit 2), so that readers only see complete, well-formed HDUs.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

from morfeo_calib.errors import MorfeoError


def astropy_fits() -> Any:
    """``astropy.io.fits``, or a MorfeoError saying how to install it."""
    try:
        from astropy.io import fits
    except ImportError:  # pragma: no cover - depends on the environment
        raise MorfeoError(
            "reading or writing FITS needs astropy: install the 'fits' extra "
            "(pip install 'morfeo_calib[fits]')"
        ) from None
    return fits


def open_fits(path: str | Path, error: type[MorfeoError], where: str | None = None) -> Any:
    """The ``HDUList`` of ``path`` with every HDU's data loaded (use it in a ``with``);
    raises ``error("<where>: not a readable FITS file (...)")`` when it is truncated,
    corrupt or not FITS. ``where`` defaults to the path."""
    fits = astropy_fits()
    from astropy.io.fits.verify import VerifyError
    from astropy.utils.exceptions import AstropyWarning

    where = str(path) if where is None else where
    hdul = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", AstropyWarning)
            hdul = fits.open(path, memmap=False)
            for hdu in hdul:
                _ = hdu.header, hdu.data  # read now: a short file fails here, named
    except (OSError, ValueError, TypeError, IndexError, KeyError, VerifyError,
            AstropyWarning) as exc:  # fmt: skip
        if hdul is not None:
            hdul.close()
        raise error(f"{where}: not a readable FITS file ({exc})") from None
    return hdul
