"""The habitat backend run for real (skipped where habitat_sim does not import; `make test-habitat`
runs it in an environment that has it): `python -m datagen generate ... sim.backend=habitat` end
to end on a procedural scene, the dataset validated by `python -m datagen validate`, and every
stored frame compared with the builtin backend's render of the same pose and K (an independent
renderer: Embree ray casting instead of OpenGL rasterisation)."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HABITAT = importlib.util.find_spec("habitat_sim") is not None
pytestmark = [pytest.mark.habitat,
              pytest.mark.skipif(not HABITAT, reason="habitat_sim does not import here "
                                 "(conda install habitat-sim headless -c conda-forge -c aihabitat)")]

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "datagen" / "procedural.yaml"
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
# one real multi-room scene at a tiny resolution, >= 10 m start-goal geodesic (as the builtin
# generate test, with the habitat backend)
TINY = [
    "sim.backend=habitat", "scenes.count=1", "scenes.presets=[apartment]", "trajectories_per_scene=1",
    "render.width=64", "render.height=48", "render.rgb_format=png", "render.depth_format=npy",
    "trajectory.step_m=0.05", "trajectory.keyframe_translation_m=0.25", "trajectory.keyframe_rotation_deg=20",
    "trajectory.look_around_every_m=5", "start_goal.max_geodesic_m=12", "start_goal.candidates=200",
]


@pytest.fixture(scope="module")
def habitat_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("habitat") / "ds"
    cmd = [sys.executable, "-m", "datagen", "generate", "--config", str(CONFIG), f"out={out}", *TINY]
    subprocess.run(cmd, check=True, env=ENV, cwd=REPO, timeout=600)
    return out


def test_habitat_dataset_validates(habitat_dataset):
    from datagen.shards import read_manifest

    subprocess.run([sys.executable, "-m", "datagen", "validate", str(habitat_dataset)], check=True, env=ENV,
                   cwd=REPO, timeout=300)
    manifest = read_manifest(habitat_dataset)
    assert manifest["source"]["backend"] == "habitat" and manifest["complete"]
    assert len(manifest["sequences"]) == 1 and manifest["sequences"][0]["num_frames"] >= 30


def test_habitat_frames_agree_with_builtin_renders(habitat_dataset):
    """Same poses, same K: z-depth within a few millimetres where both backends hit, the same
    hit pixels, colours equal up to texture filtering (GL's vs the ray caster's mip choice)."""
    from datagen.shards import SHARD_DIR, decode_sample, iter_shard, read_manifest
    from datagen.sim import open_scene
    from datagen.sources import load_description

    manifest = read_manifest(habitat_dataset)
    seq = manifest["sequences"][0]
    desc = load_description(habitat_dataset / "scenes" / seq["scene_id"])
    frames = [decode_sample(s) for s in iter_shard(habitat_dataset / SHARD_DIR / seq["shard"])]
    max_depth = manifest["config"]["perturb"]["max_depth_m"]
    diffs, hit_agree, colour_err = [], [], []
    with open_scene(desc, backend="builtin") as builtin:
        for fr in frames:
            h, w = fr.depth_m.shape
            rgb_b, depth_b = builtin.render(fr.K, w, h, fr.cam2world)
            depth_b = np.where(depth_b <= max_depth, depth_b, 0.0)  # the generator's storage rule
            both = (fr.depth_m > 0) & (depth_b > 0)
            diffs.append(np.abs(fr.depth_m[both] - depth_b[both]))
            hit_agree.append(np.mean((fr.depth_m > 0) == (depth_b > 0)))
            colour_err.append(np.abs(fr.rgb.astype(float) - rgb_b.astype(float)).mean())
    d = np.concatenate(diffs)
    assert len(d) > 0.9 * len(frames) * frames[0].depth_m.size
    # a pixel on a depth edge may see the near surface in one renderer and the far one in the other
    assert np.median(d) < 1e-3 and np.mean(d < 5e-3) > 0.98, (np.median(d), np.mean(d < 5e-3))
    assert min(hit_agree) > 0.99
    assert np.median(colour_err) < 10.0, colour_err
