"""The pupil-registration and actuator-set fields: defaults leave every hash unchanged,
bad values are refused naming the field, explicit actuator lists and the selection by
the reach of the influence function."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.config.loader import config_sha256, parse_config
from morfeo_calib.config.models import PupilRegistration
from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.modes.planes import plane_models
from tests.conftest import MINI, mutated_yaml
from tests.unit.config.test_validators import _set, problems_after


def _explicit_defaults(data):
    """mini with every pupil-registration and actuator-set field written at its default."""
    for w in data["wfs"]:
        w["pupil_registration"] = {
            "shift_x_subap": 0.0,
            "shift_y_subap": 0.0,
            "magnification": 0.0,
            "anamorphosis_0": 0.0,
            "anamorphosis_45": 0.0,
        }
    for d in data["dms"]:
        d["actuator_selection"] = "centre"


def test_defaults_are_left_out_of_dumps(mini_cfg):
    dump = mini_cfg.model_dump(mode="json")
    assert "pupil" not in dump and "true_wfs_pupil" not in dump["validation"]
    assert all("pupil_registration" not in w for w in dump["wfs"])
    assert all(
        "actuator_selection" not in d and "actuator_positions_m" not in d for d in dump["dms"]
    )
    # the same configuration with those fields written out at their defaults hashes the
    # same: adding the fields changed no key of a configuration that does not use them
    explicit = parse_config(mutated_yaml(MINI, _explicit_defaults), source="explicit.yaml")
    assert explicit == mini_cfg
    assert config_sha256(explicit) == config_sha256(mini_cfg)


def test_a_registration_is_dumped_and_read_back(mini_cfg):
    reg = PupilRegistration(shift_x_subap=0.3, magnification=0.01)
    w = mini_cfg.wfs[0].model_copy(update={"pupil_registration": reg})
    dump = w.model_dump(mode="json")
    assert dump["pupil_registration"]["shift_x_subap"] == 0.3
    assert type(w).model_validate(dump) == w


@pytest.mark.parametrize(
    "mutate, path, words",
    [
        (
            _set("wfs", 0, "pupil_registration", {"shift_x_subap": 9.0}),
            "wfs[0].pupil_registration.shift_x_subap",
            "less than or equal",
        ),  # noqa: E501
        (
            _set("wfs", 0, "pupil_registration", {"spin": 1.0}),
            "wfs[0].pupil_registration.spin",
            "unknown key",
        ),  # noqa: E501
        (
            _set("validation", {"true_wfs_pupil": {"LGSWFS9": {}}}),
            "validation.true_wfs_pupil.LGSWFS9",
            "no WFS",
        ),  # noqa: E501
        (
            _set("dms", 0, "actuator_positions_m", [[0.0, 0.0], [0.3, 0.0]]),
            "dms[0].actuator_positions_m[1]",
            "lattice",
        ),  # noqa: E501
        (
            _set("dms", 0, "actuator_positions_m", [[0.0, 0.0], [0.0, 0.0]]),
            "dms[0].actuator_positions_m[1]",
            "duplicate",
        ),  # noqa: E501
        (
            _set("dms", 0, "actuator_selection", "nearest"),
            "dms[0].actuator_selection",
            "Input should be",
        ),  # noqa: E501
    ],
)
def test_bad_values_name_their_field(mutate, path, words):
    probs = problems_after(mutate)
    hits = [p for p in probs if p.path == path]
    assert hits, [(p.path, p.message) for p in probs]
    assert any(words in p.message for p in hits), [p.message for p in hits]


def test_explicit_actuator_list_is_used(mini_cfg):
    pos = [[i * 0.8, j * 0.8] for i in range(-4, 5) for j in range(-4, 5)]
    cfg = parse_config(mutated_yaml(MINI, _set("dms", 0, "actuator_positions_m", pos)))
    got = derived.dm_actuator_positions(cfg, cfg.dms[0])
    assert np.array_equal(got, np.array(pos))
    assert len(plane_models(cfg)["M4"].positions) == 81


def test_influence_selection_keeps_the_actuators_that_reach_the_lit_pupil(mini_cfg):
    """M4 of mini seen by LGSWFS1: against the full grid (every actuator whose influence
    exceeds 1e-10 of its peak in the lit annulus), the centre selection drops 12.9 % of
    the interaction matrix's norm (actuators behind the central obstruction and beyond
    the edge); the selection by the 1 % reach drops < 0.1 %, and keeps the centre set."""
    dm = mini_cfg.dms[0]

    def with_m4(**kw):
        d = dm.model_copy(update=kw)
        return mini_cfg.model_copy(update={"dms": (d,) + mini_cfg.dms[1:]})

    full_cfg = with_m4(actuator_selection="influence", actuator_min_influence=1e-10)
    full = derived.dm_actuator_positions(full_cfg, full_cfg.dms[0])
    pm = plane_models(full_cfg)["M4"]
    d = interaction_block(full_cfg, wfs_geometry(full_cfg, "LGSWFS1"), pm).zonal.toarray()

    def dropped(cfg):
        kept = {tuple(np.round(p / dm.pitch_m).astype(int)) for p in
                derived.dm_actuator_positions(cfg, cfg.dms[0])}  # fmt: skip
        out = [
            i for i, p in enumerate(full) if tuple(np.round(p / dm.pitch_m).astype(int)) not in kept
        ]
        return np.linalg.norm(d[:, out]) / np.linalg.norm(d)

    centre = dropped(mini_cfg)
    reach = dropped(with_m4(actuator_selection="influence"))
    assert centre > 0.1 and reach < 1e-3, (centre, reach)
    c_set = {tuple(p) for p in derived.dm_actuator_positions(mini_cfg, dm)}
    r_cfg = with_m4(actuator_selection="influence")
    assert c_set <= {tuple(p) for p in derived.dm_actuator_positions(r_cfg, r_cfg.dms[0])}
    assert derived.actuator_reach_m(r_cfg.dms[0]) == pytest.approx(
        0.8 * np.sqrt(np.log(100) / np.log(1 / 0.3))
    )
