"""The one floor rule (datagen.sim.floors): floor heights from navigable surface pieces and their
areas, and the floor index of a height. Expected values are built by hand."""
import numpy as np
import pytest

from datagen.sim.floors import floor_index, floor_levels


def test_two_floors_and_stairs():
    rng = np.random.default_rng(0)
    # 60 m^2 at y = 0, 40 m^2 at y = 2.8 (0.01 m^2 pieces), a stair of 2 m^2 spread over 0..2.8
    h = np.concatenate([np.zeros(6000), np.full(4000, 2.8), rng.uniform(0, 2.8, 200)])
    levels = floor_levels(h, 0.01, separation=1.5)
    np.testing.assert_allclose(levels, [0.0, 2.8], atol=1e-9)
    assert floor_index(0.1, levels) == 0 and floor_index(2.7, levels) == 1
    assert isinstance(floor_index(0.1, levels), int)
    np.testing.assert_array_equal(floor_index(np.array([0.0, 1.3, 1.5, 2.8]), levels), [0, 0, 1, 1])


def test_levels_closer_than_the_separation_are_one_floor():
    # a 0.4 m step between two large areas (a sunken living room) is one floor at the larger one
    h = np.concatenate([np.zeros(3000), np.full(2000, 0.4)])
    np.testing.assert_allclose(floor_levels(h, 0.01, separation=1.5), [0.0])
    np.testing.assert_allclose(floor_levels(h, 0.01, separation=0.3), [0.0, 0.4])


def test_areas_weight_the_pieces():
    # few large pieces outweigh many small ones: by area the upper level is the floor
    h = np.concatenate([np.zeros(100), np.full(10, 3.0)])
    areas = np.concatenate([np.full(100, 0.001), np.full(10, 5.0)])  # 0.1 m^2 vs 50 m^2
    np.testing.assert_allclose(floor_levels(h, areas, separation=1.5), [3.0])


def test_small_areas_are_not_floors():
    # a 0.5 m^2 landing is under the 1 m^2 minimum even though it is flat
    h = np.concatenate([np.zeros(5000), np.full(50, 1.7)])
    np.testing.assert_allclose(floor_levels(h, 0.01, separation=1.5), [0.0])


def test_no_pieces():
    assert floor_levels(np.zeros(0), 0.01, separation=1.5).shape == (0,)
    assert floor_index(1.0, np.zeros(0)) == 0


@pytest.mark.parametrize("y,expected", [(-0.5, 0), (1.39, 0), (1.41, 1), (9.0, 2)])
def test_nearest_level(y, expected):
    assert floor_index(y, np.array([0.0, 2.8, 5.6])) == expected
