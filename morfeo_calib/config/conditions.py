"""Observing conditions of a build node, and the one elevation ↔ zenith-angle conversion.

The pipeline's condition nodes are keyed by the telescope *elevation* [deg] (what an
operator sets, ``--elevation``); the atmosphere models use the *zenith angle*
``z = 90° − elevation`` [deg]. The conversion is written here only: every other module
calls :func:`zenith_from_elevation` / :func:`elevation_from_zenith` or uses
:class:`Conditions`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: Elevations a node may have [deg]: above 10° (zenith angle below 80°, the validity
#: range of the atmosphere models), up to the zenith.
MIN_ELEVATION_DEG = 10.0
MAX_ELEVATION_DEG = 90.0


def zenith_from_elevation(elevation_deg: float) -> float:
    """Zenith angle [deg] of a line of sight at ``elevation_deg`` [deg]."""
    return 90.0 - float(elevation_deg)


def elevation_from_zenith(zenith_angle_deg: float) -> float:
    """Elevation [deg] of a line of sight at ``zenith_angle_deg`` [deg]."""
    return 90.0 - float(zenith_angle_deg)


def configured_elevation(cfg: Any) -> float:
    """The configuration's own elevation [deg] (``90° − atmosphere.zenith_angle_deg``)."""
    return elevation_from_zenith(cfg.atmosphere.zenith_angle_deg)


@dataclass(frozen=True)
class Conditions:
    """The observing conditions of one node: the elevation [deg] (more to come)."""

    elevation_deg: float

    @property
    def zenith_angle_deg(self) -> float:
        return zenith_from_elevation(self.elevation_deg)

    @classmethod
    def from_zenith(cls, zenith_angle_deg: float) -> Conditions:
        return cls(elevation_from_zenith(zenith_angle_deg))

    @classmethod
    def of_config(cls, cfg: Any) -> Conditions:
        """The configuration's own conditions (``atmosphere.zenith_angle_deg``)."""
        return cls.from_zenith(cfg.atmosphere.zenith_angle_deg)

    @classmethod
    def from_node(cls, node: Mapping[str, Any], cfg: Any) -> Conditions:
        """A node's conditions; without ``elevation_deg``, the configuration's."""
        el = node.get("elevation_deg")
        return cls.of_config(cfg) if el is None else cls(float(el))

    def check(self) -> None:
        """``ValueError`` naming the elevation when it is outside (10°, 90°]."""
        if not MIN_ELEVATION_DEG < self.elevation_deg <= MAX_ELEVATION_DEG:
            raise ValueError(
                f"elevation {self.elevation_deg:g}° is outside ({MIN_ELEVATION_DEG:g}°, "
                f"{MAX_ELEVATION_DEG:g}°] (zenith angle < 80°)"
            )

    def as_node(self) -> dict[str, float]:
        return {"elevation_deg": float(self.elevation_deg)}
