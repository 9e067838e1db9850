"""Parameter spaces: the paper's ranges and bounds, validation messages."""

import numpy as np
import pytest

import envs


def test_spaces_hold_the_papers_ranges_and_bounds():
    car = envs.param_space("carracing")
    assert car.names == ("kappa", "p") and car.dim == 2
    np.testing.assert_array_equal(car.low, [0.31, 0.05])
    np.testing.assert_array_equal(car.high, [0.71, 0.13])
    np.testing.assert_array_equal(car.default, [0.31, 0.05])
    np.testing.assert_array_equal(car.init_bound, [0.32, 0.051])
    np.testing.assert_array_equal(car.reverse_init_bound, [0.70, 0.129])
    walker = envs.param_space("walker")
    assert walker.names == ("f", "rho", "s") and walker.dim == 3
    np.testing.assert_array_equal(walker.low, [2.0, 0.0, 0.0])
    np.testing.assert_array_equal(walker.high, [3.0, 0.2, 0.01])
    np.testing.assert_array_equal(walker.default, [2.5, 0.0, 0.0])
    np.testing.assert_array_equal(walker.init_bound, [2.1, 0.02, 0.001])
    np.testing.assert_array_equal(walker.reverse_init_bound, [2.9, 0.18, 0.009])


@pytest.mark.parametrize("name", ["carracing", "walker"])
def test_ranges_nest(name):
    sp = envs.param_space(name)
    assert np.all(sp.valid_low <= sp.low) and np.all(sp.low < sp.high) and np.all(sp.high <= sp.valid_high)
    for point in (sp.default, sp.init_bound, sp.reverse_init_bound):
        assert np.all(sp.low <= point) and np.all(point <= sp.high)
    with pytest.raises(ValueError):
        sp.low[0] = 0.0  # module constants are read-only


def test_validate_and_errors():
    sp = envs.param_space("carracing")
    np.testing.assert_array_equal(sp.validate([0.5, 0.1]), [0.5, 0.1])
    with pytest.raises(ValueError, match=r"kappa=1.5 is outside its valid range \[0.05, 1\]"):
        sp.validate([1.5, 0.1])
    with pytest.raises(ValueError, match=r"p=0.2 is outside the curriculum range \[0.05, 0.13\]"):
        sp.validate_in_range([0.5, 0.2], what="init bound")
    with pytest.raises(ValueError, match="unknown environment 'lunar'"):
        envs.param_space("lunar")
