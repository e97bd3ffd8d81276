"""The one validator: type, NaN and range errors name the key and the allowed interval."""

from __future__ import annotations

import math

import pytest

from ballbeam_env.params import ConfigError as ParamsConfigError
from ballbeam_env.params import PlantParams, from_mapping
from ballbeam_env.validation import ConfigError, check_bool, check_int, check_keys, check_number, check_vector


def test_numbers_in_and_out_of_the_interval():
    assert check_number("plant", "L", 1, 0.0, 10.0, lo_open=True) == 1.0
    assert check_number("", "x", math.inf) == math.inf  # the default interval includes infinities
    with pytest.raises(ConfigError, match=r"^plant\.L = 0 is out of range; allowed \(0\.0, 10\.0\]$"):
        check_number("plant", "L", 0, 0.0, 10.0, lo_open=True)
    with pytest.raises(ConfigError, match=r"^u_max = 10 is out of range; allowed \[0, 10\)$"):
        check_number("", "u_max", 10, 0, 10, hi_open=True)
    with pytest.raises(ConfigError, match="x must be a number, got NaN"):
        check_number("", "x", float("nan"))
    for bad in (True, "1", None, [1.0]):
        with pytest.raises(ConfigError, match=r"^a\.x must be a number, got"):
            check_number("a", "x", bad)


def test_integers_flags_and_vectors():
    assert check_int("ppo", "n_steps", 8, 1, 10**9) == 8
    for bad in (8.0, True, "8"):
        with pytest.raises(ConfigError, match=r"ppo\.n_steps must be an integer"):
            check_int("ppo", "n_steps", bad, 1, 10**9)
    with pytest.raises(ConfigError, match=r"allowed integers in \[1, 4\]"):
        check_int("ppo", "n", 5, 1, 4)
    assert check_bool("lqr", "feedforward", False) is False
    with pytest.raises(ConfigError, match="lqr.feedforward must be true or false, got int 1"):
        check_bool("lqr", "feedforward", 1)
    assert check_vector("p", "q", [1, 2], 2, 0, 5) == (1.0, 2.0)
    with pytest.raises(ConfigError, match=r"p\.q\[1\] = 7 is out of range"):
        check_vector("p", "q", [1, 7], 2, 0, 5)
    with pytest.raises(ConfigError, match="must have 2 entries"):
        check_vector("p", "q", [1], 2)


def test_the_parameter_dataclasses_use_it():
    assert ParamsConfigError is ConfigError
    with pytest.raises(ConfigError, match=r"^plant\.tau = -1\.0 is out of range; allowed \(0"):
        PlantParams(tau=-1.0)


def test_unknown_keys_are_named_with_the_allowed_ones():
    check_keys("plant", {"K": 1.0, "L": 0.4}, {"K", "L", "tau"})  # a subset passes
    check_keys("plant", {}, set())
    with pytest.raises(
        ConfigError, match=r"^unknown key\(s\) \['Kk', 'mass'\] in plant; allowed: \['K', 'L'\]$"
    ):
        check_keys("plant", {"mass": 1, "K": 2, "Kk": 3}, ["L", "K"])
    with pytest.raises(ValueError, match=r"unknown key\(s\) \[1, 'a'\] in opts") as err:  # any error class
        check_keys("opts", {"a": 0, 1: 0}, {"b"}, ValueError)
    assert type(err.value) is ValueError
    # the dataclass sections' reader uses it
    with pytest.raises(ParamsConfigError, match=r"unknown key\(s\) \['mass'\] in plant_params; allowed: \["):
        from_mapping(PlantParams, {"mass": 1}, "plant_params")
