"""datagen.startgoal on real procedural scenes with the builtin simulator."""
import numpy as np
import pytest

pytest.importorskip("embreex")

from datagen.config import StartGoalConfig  # noqa: E402
from datagen.startgoal import NoValidPair, region_candidates, sample_start_goal  # noqa: E402


# Its module-scoped fixture is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = pytest.mark.xdist_group("datagen_startgoal")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from datagen.scenes.procedural import generate
    from datagen.sim import open_scene

    root = tmp_path_factory.mktemp("sg")
    out = {p: open_scene(generate(3, root, preset=p), agent_radius=0.18) for p in ("apartment", "multi-floor")}
    yield out
    for s in out.values():
        s.close()


@pytest.mark.slow
def test_pairs_satisfy_constraints(scenes):
    from datagen.scenes.semantic import RegionLookup

    sim = scenes["apartment"]
    lookup = RegionLookup.from_scene(sim.scene)  # regions straight from the semantic files
    levels = sim.floor_heights()
    cfg = StartGoalConfig(min_geodesic_m=10.0, candidates=300)
    cands = region_candidates(sim, np.random.default_rng(1), cfg.candidates)
    # candidates come from the main island: every one reaches the first
    assert np.isfinite([sim.geodesic_distance(cands[0][0], p) for p in cands[0][::15]]).all()
    for seed in range(4):
        sg = sample_start_goal(sim, np.random.default_rng(seed), cfg, levels, cands)
        assert sim.geodesic_distance(sg.start, sg.goal) >= 10.0
        assert abs(sim.geodesic_distance(sg.start, sg.goal) - sg.geodesic_m) < 1e-9
        assert sim.is_navigable(sg.start) and sim.is_navigable(sg.goal)
        assert lookup.region_of(sg.start) == sg.start_region >= 0
        assert lookup.region_of(sg.goal) == sg.goal_region >= 0
        assert sg.start_region != sg.goal_region


def test_floor_change(scenes):
    sim = scenes["multi-floor"]
    levels = sim.floor_heights()
    assert len(levels) >= 2
    cfg = StartGoalConfig(min_geodesic_m=10.0, require_floor_change=True, candidates=300)
    sg = sample_start_goal(sim, np.random.default_rng(0), cfg, levels)
    assert sg.start_floor != sg.goal_floor
    assert (sg.start_floor, sg.goal_floor) == (sim.floor_index(sg.start), sim.floor_index(sg.goal))
    assert abs(sim.floor_height(sg.start) - sim.floor_height(sg.goal)) > 1.5  # really another storey
    path = sim.shortest_path(sg.start, sg.goal)
    assert np.ptp(path[:, 1]) > 1.5  # the planned path climbs the stairs


def test_impossible_constraints_give_reasons(scenes):
    sim = scenes["apartment"]
    levels = sim.floor_heights()
    with pytest.raises(NoValidPair, match="single floor"):
        sample_start_goal(sim, np.random.default_rng(0), StartGoalConfig(require_floor_change=True), levels)
    calls = []
    real = sim.geodesic_distance
    sim.geodesic_distance = lambda a, b: calls.append(1) or real(a, b)  # count queries on the real sim
    try:
        with pytest.raises(NoValidPair, match=r"geodesic >= 500 m.*after 25 tries"):
            sample_start_goal(sim, np.random.default_rng(0), StartGoalConfig(min_geodesic_m=500.0, max_tries=25), levels)
    finally:
        del sim.geodesic_distance
    assert 0 < len(calls) <= 25
    # no annotated region: every candidate is outside (-1)
    pts = sim.sample_navigable(50, np.random.default_rng(0))
    with pytest.raises(NoValidPair, match="annotated region"):
        sample_start_goal(sim, np.random.default_rng(0), StartGoalConfig(), levels, (pts, np.full(50, -1)))
