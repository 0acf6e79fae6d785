"""datagen.route on a generated procedural house: chained goals make the route cross the asked
number of rooms, counted independently from the scene's semantic files along the route."""
import numpy as np
import pytest

from datagen.config import StartGoalConfig
from datagen.route import extend_route
from datagen.scenes.procedural import generate
from datagen.scenes.semantic import RegionLookup
from datagen.sim import open_scene
from datagen.startgoal import region_candidates, sample_start_goal, scene_floor_levels


# Its module-scoped fixture is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = pytest.mark.xdist_group("datagen_route")


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    desc = generate(3, tmp_path_factory.mktemp("house"), preset="house", texture_size=32)
    with open_scene(desc, backend="builtin", agent_radius=0.18) as sim:
        yield sim


def _dense(path, step=0.05):
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + np.outer(np.arange(1, n + 1) / n, b - a))
    return np.concatenate(out)


@pytest.mark.slow
@pytest.mark.parametrize("trajectory", [0, 1])
def test_chained_route_crosses_min_regions_rooms(house, trajectory):
    sim = house
    cfg = StartGoalConfig(min_geodesic_m=10.0, max_geodesic_m=12.0, candidates=300, min_regions=5,
                          max_extra_goals=4, leg_min_geodesic_m=3.0, leg_max_geodesic_m=15.0)
    rng = np.random.default_rng(trajectory)
    cands = region_candidates(sim, rng, cfg.candidates)
    sg = sample_start_goal(sim, rng, cfg, scene_floor_levels(sim), cands)
    pair = np.asarray(sim.shortest_path(sg.start, sg.goal))
    lookup = RegionLookup.from_scene(sim.scene)
    pair_regions = set(lookup.regions_of(_dense(pair)).tolist()) - {-1}
    assert len(pair_regions) < 5  # the single pair does not reach the target: chaining must
    route = extend_route(sim, np.random.default_rng(10 + trajectory), pair, sg.goal, cands, cfg)
    # the route starts with the pair's path and ends at the last goal
    assert np.array_equal(route.path[:len(pair)], pair) and np.allclose(route.path[-1], route.goals[-1])
    assert len(route.goals) >= 2 and np.allclose(route.goals[0], sg.goal)
    # rooms crossed, recomputed from the semantic files along the dense route
    crossed = set(lookup.regions_of(_dense(route.path)).tolist()) - {-1}
    assert len(crossed) >= 5 and set(route.regions) <= crossed
    # every leg is a walkable path between consecutive goals of the asked length
    ends = [sg.goal] + route.goals[1:]
    for a, b in zip(ends[:-1], ends[1:]):
        assert cfg.leg_min_geodesic_m - 1e-6 <= sim.geodesic_distance(a, b) <= cfg.leg_max_geodesic_m + 1e-6
    assert all(sim.is_navigable(p) for p in _dense(route.path, 0.1))


def test_no_chaining_when_off(house):
    sim = house
    cfg = StartGoalConfig(min_regions=0)
    pair = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    route = extend_route(sim, np.random.default_rng(0), pair, pair[-1], (np.zeros((0, 3)), np.zeros(0, int)), cfg)
    assert np.array_equal(route.path, pair) and len(route.goals) == 1
