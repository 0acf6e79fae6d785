"""datagen.config: the shipped configs load and bad values are rejected naming the key."""
from pathlib import Path

import numpy as np
import pytest

from datagen.config import DatagenConfig, check_config
from datagen.generate import hashed_config, intrinsics, plan_jobs, takes_stairs, trajectories_per_scene
from datagen.sources import list_scenes
from slamformer.core.config import ConfigError, config_hash, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "datagen"


def test_shipped_configs_load():
    proc = load_config(DatagenConfig, CONFIGS / "procedural.yaml", ["out=/tmp/x"])
    check_config(proc)
    assert proc.scenes.source == "procedural" and proc.start_goal.min_geodesic_m == 10.0
    assert proc.sim.backend == "builtin" and proc.trajectory.keyframe_translation_m == 0.1
    for name, size in (("hm3d.yaml", (518, 392)), ("hm3d_224.yaml", (224, 224))):
        cfg = load_config(DatagenConfig, CONFIGS / name, ["out=/tmp/x", "scenes.root=/data/hm3d"])
        check_config(cfg)
        assert cfg.scenes.source == "hm3d" and cfg.scenes.split == "train" and cfg.scenes.semantic_only
        assert (cfg.render.width, cfg.render.height) == size and cfg.num_trajectories == 300
        assert cfg.start_goal.min_geodesic_m == 10.0
        with pytest.raises(ConfigError, match="scenes.root"):
            check_config(load_config(DatagenConfig, CONFIGS / name, ["out=/tmp/x"]))


def test_bad_values_name_the_key():
    with pytest.raises(ConfigError, match="start_goal.min_geodsic_m|min_geodsic_m"):
        load_config(DatagenConfig, CONFIGS / "procedural.yaml", ["out=/x", "start_goal.min_geodsic_m=3"])
    with pytest.raises(ConfigError, match="out"):
        load_config(DatagenConfig, CONFIGS / "procedural.yaml", [])
    for override, key in (("perturb.distribution=cauchy", "perturb.distribution"),
                          ("trajectory.step_m=0.5", "trajectory.step_m"),
                          ("scenes.source=nowhere", "scenes.source"),
                          ("start_goal.max_geodesic_m=5", "start_goal.max_geodesic_m"),
                          ("perturb.rotation_deg=[1,2]", "perturb.rotation_deg"),
                          ("perturb.mode=brownian", "perturb.mode"),
                          ("perturb.jitter_fraction=1.5", "perturb.jitter_fraction"),
                          ("perturb.correlation_length_m=0", "perturb.correlation_length_m"),
                          ("perturb.max_near_share=2", "perturb.max_near_share")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            check_config(load_config(DatagenConfig, CONFIGS / "procedural.yaml", ["out=/x", override]))


def test_job_plan_and_hash():
    cfg = load_config(DatagenConfig, CONFIGS / "procedural.yaml", ["out=/a", "num_trajectories=7", "scenes.count=3"])
    assert trajectories_per_scene(cfg, 3) == [3, 2, 2]
    jobs = plan_jobs(cfg, list_scenes(cfg))
    assert [j.index for j in jobs] == list(range(7))
    assert jobs[0].shard == "train-000000.tar" and jobs[3].sequence_id == "proc-loft-1_000"
    # where a dataset is written does not change its hash; what is generated does
    other = load_config(DatagenConfig, CONFIGS / "procedural.yaml", ["out=/b", "num_trajectories=7", "scenes.count=3",
                                                                    "scenes.cache_dir=/c"])
    assert config_hash(hashed_config(cfg)) == config_hash(hashed_config(other))
    seed = load_config(DatagenConfig, CONFIGS / "procedural.yaml", ["out=/a", "num_trajectories=7", "scenes.count=3",
                                                                   "seed=1"])
    assert config_hash(hashed_config(cfg)) != config_hash(hashed_config(seed))
    K = intrinsics(cfg)
    assert K[0, 2] == (cfg.render.width - 1) / 2 and K[1, 2] == (cfg.render.height - 1) / 2
    assert K[0, 0] == K[1, 1] and np.isclose(K[0, 0], cfg.render.width / 2)  # 90 deg hfov


def test_floor_change_fraction_is_exact():
    for f in (0.0, 0.3, 0.5, 1.0):
        picks = [takes_stairs(k, f) for k in range(20)]
        assert sum(picks) == int(20 * f)
    assert [takes_stairs(k, 0.5) for k in range(4)] == [False, True, False, True]


def test_scene_cache_refuses_scenes_of_another_generator_or_params(tmp_path):
    """A cached procedural scene is reused as long as it is what the generator would make now;
    one made with other scenes.params or by another generator version is refused, naming its
    folder, and never regenerated behind the dataset's back."""
    import json

    from datagen.sources import materialize

    def cfg_with(params):
        return load_config(DatagenConfig, None, [f"out={tmp_path / 'out'}", f"scenes.cache_dir={tmp_path / 'cache'}",
                                                 "scenes.presets=[apartment]", "scenes.count=1",
                                                 f"scenes.params={json.dumps(params)}"])

    lit = cfg_with({"texture_size": 32})
    entry = list_scenes(lit)[0]
    first = materialize(entry, lit)
    again = materialize(entry, lit)
    assert again.mesh_path == first.mesh_path
    with pytest.raises(ValueError, match=f"{entry.key}.*scenes.params"):
        materialize(entry, cfg_with({"texture_size": 32, "lighting": False}))
    rooms_json = Path(first.metadata["rooms_json"])
    rooms = json.loads(rooms_json.read_text())
    rooms["generator_version"] = "1"  # as a cache filled by the unlit generator left it
    rooms_json.write_text(json.dumps(rooms))
    with pytest.raises(ValueError, match="generator version 1"):
        materialize(entry, lit)
