"""Scenario files: every case of the issue is there, each loads, bad files say what is wrong."""

import pytest

from common.errors import ConfigError
from services.sim import objects
from services.sim.scenario import list_scenarios, load_scenario


def test_every_case_is_a_file():
    names = set(list_scenarios())
    for o in ("banana", "mayo_bottle", "cereal_box"):
        for tag in ("flat", "45", "90", "rot45", "rot90"):
            assert f"systematic_{o}_{tag}" in names
    for o in objects.HOUSEHOLD_A:
        assert f"household_a_{o}" in names
    for o in objects.HOUSEHOLD_B:
        assert f"household_b_{o}" in names
    assert "bare_hand" in names
    assert any(n.startswith("clutter_") for n in names)


def test_all_load_and_name_known_objects():
    for name in list_scenarios():
        sc = load_scenario(name)
        assert sc.name == name
        assert sc.object is None or sc.object in objects.OBJECTS
        assert sc.grip == "auto" or sc.grip in objects.GRIPS
        if sc.group == "clutter":
            assert sc.clutter > 0
        if sc.group == "bare_hand":
            assert sc.object is None
    rot = load_scenario("systematic_mayo_bottle_rot90")
    assert rot.rotate_deg == 90.0 and rot.hand_angle_deg == 0.0


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="--list"):
        load_scenario("no_such_case")
    bad = tmp_path / "bad.toml"
    bad.write_text('objekt = "mug"\n')
    with pytest.raises(ConfigError, match="unknown keys"):
        load_scenario(bad)
    bad.write_text('group = "nonsense"\n')
    with pytest.raises(ConfigError, match="group"):
        load_scenario(bad)
    ok = tmp_path / "mine.toml"
    ok.write_text('object = "mug"\nclutter = 2\n')
    sc = load_scenario(ok)
    assert sc.name == "mine" and sc.object == "mug" and sc.clutter == 2 and sc.group == "user"
