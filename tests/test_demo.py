"""The README's first command (`make demo` = `python -m training.demo`) end to end, shrunk."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_demo_runs_every_stage_and_resumes(tmp_path):
    # Every stage at a small size: keyframes 0.3 m / 20 deg apart on a 5 cm walk (the default's
    # 0.1 m on 2 cm gave 919 keyframes, whose validate and inspect took longer than the rest),
    # the model stage on four 56x42 views.
    cmd = [sys.executable, "-m", "training.demo", "--config", "configs/demo.yaml", f"out={tmp_path}", "--quiet",
           "datagen_overrides=[render.width=64,render.height=48,scenes.count=2,trajectories_per_scene=2,"
           "trajectory.step_m=0.05,trajectory.keyframe_translation_m=0.3,trajectory.keyframe_rotation_deg=20]",
           "resolution=[56,42]", "num_views=4",
           "train_steps=4", "train_resolution=[56,42]", "train_views=4", "eval_frames=20", "train_overrides=[eval_every=0]"]
    first = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "validate passed" in first.stdout
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert manifest["totals"]["sequences"] == 4 and manifest["totals"]["frames"] > 100
    assert all(s["start_goal_geodesic_m"] >= 10.0 for s in manifest["sequences"])
    assert len(list((tmp_path / "dataset" / "inspect").glob("*.png"))) >= 2
    assert (tmp_path / "demo_config.yaml").is_file()
    # stage 5: a training run on the generated data, its curve next to the inspect pictures
    summary = json.loads((tmp_path / "train" / "summary.json").read_text())
    assert summary["steps"] == 4 and summary["validation"]["val/sequences"] >= 1
    assert (tmp_path / "dataset" / "inspect" / "loss_curve.png").is_file()
    # stage 6: SLAM on a held-out sequence with the initial and the trained weights
    for name in ("eval_before", "eval_after"):
        results = json.loads((tmp_path / name / "results.json").read_text())
        (sid,) = results["sequences"]
        assert sid.endswith("_001") and results["mean"]["ate_rmse_m"] is not None
    assert "ATE" in first.stdout and "Chamfer" in first.stdout
    weights_mtime = (tmp_path / "train" / "model.safetensors").stat().st_mtime_ns
    shards = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "dataset" / "shards").glob("*.tar")}
    # A rerun resumes: finished shards are kept as they are.
    second = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert second.returncode == 0, second.stderr[-3000:]
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "dataset" / "shards").glob("*.tar")} == shards
    assert (tmp_path / "train" / "model.safetensors").stat().st_mtime_ns == weights_mtime  # not trained again


def test_demo_rejects_unknown_key(tmp_path):
    r = subprocess.run([sys.executable, "-m", "training.demo", f"out={tmp_path}", "modle_size=tiny"], cwd=REPO,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "modle_size" in (r.stderr + r.stdout)


def test_the_closing_verdict_follows_the_numbers():
    """The demo's last line says which scores beat their floors from the values (it once said
    "depth and relative poses beat their floors" whatever they were)."""
    from training.demo import floors_verdict

    val = {"val/full/abs_rel": 0.625, "val/baseline/abs_rel": 0.540, "val/full/rot_err_deg": 3.34,
           "val/baseline/rot_err_deg": 3.49}
    text = floors_verdict(val, {"ate_ratio": 0.706})
    assert "beats its floor: rotation, the SLAM trajectory; not yet: depth." in text
    text = floors_verdict({**val, "val/full/abs_rel": 0.4, "val/full/rot_err_deg": 3.6}, {"ate_ratio": 1.2})
    assert "beats its floor: depth; not yet: rotation, the SLAM trajectory." in text
    assert "beats its floor: nothing" in floors_verdict({}, {"ate_ratio": None})
