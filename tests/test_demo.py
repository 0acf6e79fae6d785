"""The README's first command (`make demo` = `python -m training.demo`) end to end, shrunk."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_demo_runs_every_stage_and_resumes(tmp_path):
    cmd = [sys.executable, "-m", "training.demo", "--config", "configs/demo.yaml", f"out={tmp_path}", "--quiet",
           "datagen_overrides=[render.width=64,render.height=48,scenes.count=2,trajectories_per_scene=1]"]
    first = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "validate passed" in first.stdout
    manifest = json.loads((tmp_path / "dataset" / "manifest.json").read_text())
    assert manifest["totals"]["sequences"] == 2 and manifest["totals"]["frames"] > 50
    assert all(s["start_goal_geodesic_m"] >= 10.0 for s in manifest["sequences"])
    assert len(list((tmp_path / "dataset" / "inspect").glob("*.png"))) >= 2
    assert (tmp_path / "demo_config.yaml").is_file()
    shards = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "dataset" / "shards").glob("*.tar")}
    # A rerun resumes: finished shards are kept as they are.
    second = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert second.returncode == 0, second.stderr[-3000:]
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "dataset" / "shards").glob("*.tar")} == shards


def test_demo_rejects_unknown_key(tmp_path):
    r = subprocess.run([sys.executable, "-m", "training.demo", f"out={tmp_path}", "modle_size=tiny"], cwd=REPO,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "modle_size" in (r.stderr + r.stdout)
