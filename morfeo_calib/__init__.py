"""morfeo_calib: calibration and control-matrix generation for the MORFEO MCAO relay.

Conventions (SI inside, slope ordering, sky directions, matrix shapes) are documented in
``docs/conventions.md`` and in each module's docstring.
"""

__version__ = "0.1.0"

#: Version of the conventions written into every product (see docs/conventions.md).
CONVENTIONS_VERSION = "1"
