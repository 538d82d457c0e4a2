"""Scenario: defaults, TOML round trip, overrides, and one-line errors naming the field."""

import math
import tomllib

import numpy as np
import pytest

import jaxftc
from jaxftc.scenario import Scenario, ScenarioError, load, parse_override


def test_defaults_are_the_papers():
    s = Scenario()
    assert (s.nominal.cart_mass, s.nominal.pole_mass, s.nominal.pole_length) == (1.0, 0.1, 0.3)
    assert s.plant.cart_mass == pytest.approx(1.1) and s.plant.pole_mass == pytest.approx(0.11)
    assert (s.filter.forgetting_factor, s.filter.bandwidth) == (12.0, 8.8)
    assert s.controller.state_weight == (10.0,) * 4 and s.controller.input_weight == 1.0
    assert (s.friction.coulomb, s.friction.static, s.friction.viscous) == (0.25, 0.4, 0.6)
    assert s.friction.stribeck_velocity == 0.02
    assert s.simulation.sample_time == 1e-3 and s.n_steps == 40000
    assert s.window == (20.0, 40.0)
    assert s.noise.state_std == (1e-4, 1e-2, 1e-3, 1e-2) and s.disturbance.std == 5e-3


def test_toml_round_trip_and_overrides(tmp_path):
    s = Scenario().with_overrides(
        [
            "friction.model=lugre",
            "simulation.substeps=8",
            "filter.max_covariance=500",
            "noise.state_std=[0, 0, 0, 0]",
            "metrics.window_start=5",
        ]
    )
    text = s.to_toml()
    assert Scenario.from_dict(tomllib.loads(text)) == s
    path = tmp_path / "s.toml"
    path.write_text(text)
    loaded, extras = load(path, ["simulation.seed=3", "montecarlo.runs=10"], ("montecarlo",))
    assert loaded.simulation.seed == 3 and loaded.friction.model == "lugre"
    assert extras == {"montecarlo": {"runs": 10}}
    assert math.isinf(Scenario().filter.max_covariance)


def test_parse_override_reads_toml_and_bare_strings():
    assert parse_override("filter.bandwidth=3") == ("filter.bandwidth", 3)
    assert parse_override("friction.model=lugre") == ("friction.model", "lugre")
    assert parse_override("noise.state_std=[1,2,3,4]") == ("noise.state_std", [1, 2, 3, 4])


@pytest.mark.parametrize(
    "override, message",
    [
        ("plant.cart_mass=0", r"^plant\.cart_mass = 0\.0: must be > 0$"),
        ("nominal.pole_mass=-0.1", r"^nominal\.pole_mass = -0\.1: must be > 0$"),
        ("noise.state_std=[0, -1, 0, 0]", r"^noise\.state_std\[1\] = -1\.0: must be >= 0$"),
        ("noise.state_std=[0, 0]", r"noise\.state_std = \[0, 0\]: must be a list of 4 numbers"),
        ("friction.colomb=1", r"unknown key 'friction\.colomb' \(allowed in \[friction\]: "),
        ("frction.coulomb=1", r"unknown section in 'frction\.coulomb'"),
        ('filter.bandwidth="fast"', r"filter\.bandwidth = 'fast': must be a number"),
        ("simulation.substeps=1.5", r"simulation\.substeps = 1\.5: must be an integer"),
        ("filter.forgetting_factor=nan", r"filter\.forgetting_factor = nan: must be finite"),
        ("plant.gravity=inf", r"plant\.gravity = inf: must be finite"),
        ("friction.model=dahl", r"friction\.model = 'dahl': must be one of stribeck, "),
        (
            "simulation.sample_time=40",
            r"simulation\.sample_time = 40\.0: must be below "
            r"simulation\.duration = 40\.0",
        ),
        ("simulation.sample_time=0.0007", r"must be a whole number of sample times"),
        ("compensator.switch_on=41", r"compensator\.switch_on = 41\.0: must be <= "),
        ("metrics.window_start=40", r"metrics\.window_start = 40\.0: must be below"),
        ("compensator.kind=true", r"compensator\.kind = True: must be a string"),
        ("filter", r"override 'filter' must look like section\.key=value"),
        (
            "friction.model=lugre",
            r"simulation\.substeps = 1: friction\.model = 'lugre' with "
            r"lugre_stiffness = 10000\.0 needs substeps >= 8",
        ),
    ],
)
def test_bad_values_raise_one_line_naming_the_field(override, message):
    with pytest.raises(ScenarioError, match=message) as info:
        Scenario().with_overrides([override])
    assert "\n" not in str(info.value)


def test_bad_config_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\ncart_mass = = 1\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(bad)
    with pytest.raises(ScenarioError, match="file not found"):
        load(tmp_path / "missing.toml")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[plantt]\ncart_mass = 1\n")
    with pytest.raises(ScenarioError, match=r"unknown section \[plantt\]"):
        load(unknown)


def test_a_scenario_file_marks_the_keys_that_do_nothing():
    # The linear axis ships an explicit gain: its LQR weights design nothing.
    axis = jaxftc.default_scenario("linear_axis")
    assert axis.controller.gain is not None
    lines = {line.split(" = ")[0]: line for line in axis.to_toml().splitlines() if " = " in line}
    for key in ("state_weight", "input_weight"):
        assert "INACTIVE: controller.gain is set" in lines[key]
    # Changing them changes no leaf of the built loop.
    a = jaxftc.build(axis)
    b = jaxftc.build(axis.with_overrides({"controller.input_weight": 7.0}))
    assert np.array_equal(np.asarray(a.params.gain), np.asarray(b.params.gain))
    cart = jaxftc.default_scenario("cart_pole").to_toml()
    assert "INACTIVE" not in cart
