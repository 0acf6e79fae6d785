"""training.evaluate on a small shard dataset: the written TUM files hold the runner's
keyframe poses and the shard's GT poses at the same timestamps, results.json's ATE is what
evo (and our metric) gives on those files, and bad input / unscorable runs exit non-zero."""
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from _model_helpers import active_tiny
from data_fixtures import make_dataset, make_frames
from datagen.shards import decode_sample, iter_shard, write_manifest, write_shard
from slamformer import metrics
from slamformer.slam.outputs import read_tum
from training.evaluate import EvalConfig, evaluate_sequences, main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("eval") / "ds", {"seqA": 6, "seqB": 2}, seqs_per_shard=1)


def small_cfg(**kw):
    cfg = EvalConfig(**{"keyframes": "all", "num_points": 3000, "frontend_only": False, **kw})
    cfg.slam.image_width = 42
    cfg.slam.backend.every = 4
    return cfg


@pytest.mark.slow
def test_evaluate_writes_matching_files(dataset, tmp_path):
    model = active_tiny(seed=4)
    cfg = small_cfg()
    cfg.frontend_only = True
    res = evaluate_sequences(model, dataset, ["seqA"], cfg, tmp_path)
    row = res["sequences"]["seqA"]
    assert row["keyframes"] == 6 and row["frames"] == 6 and row["backend_passes"] == 2
    ts_est, est = read_tum(tmp_path / "seqA" / "trajectory.txt")
    ts_gt, gt = read_tum(tmp_path / "seqA" / "groundtruth.txt")
    shard_frames = [decode_sample(s) for s in iter_shard(dataset / "shards" / "train-000000.tar")]
    np.testing.assert_allclose(ts_gt, [f.info["timestamp"] for f in shard_frames])
    np.testing.assert_array_equal(ts_est, ts_gt)
    np.testing.assert_allclose(gt, np.stack([f.cam2world for f in shard_frames]), atol=1e-7)
    assert row["ate_rmse_m"] == pytest.approx(metrics.ate(gt, est)["rmse"], rel=1e-6)
    for key in ("frontend_ate_rmse_m", "rpe_trans_rmse_m", "accuracy_m", "completion_m", "chamfer_m", "fps"):
        assert np.isfinite(row[key]), key
    assert row["chamfer_m"] == pytest.approx((row["accuracy_m"] + row["completion_m"]) / 2)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["mean"]["ate_rmse_m"] == pytest.approx(row["ate_rmse_m"]) and "seqA" in saved["sequences"]
    assert "| seqA |" in (tmp_path / "results.md").read_text()
    import cv2
    png = cv2.imread(str(tmp_path / "seqA" / "trajectory.png"))
    assert png is not None and png.std() > 0
    exe = Path(sys.executable).parent / "evo_ape"
    if not exe.exists():
        pytest.skip("evo not installed (dev extra)")
    z = tmp_path / "evo.zip"
    subprocess.run([str(exe), "tum", str(tmp_path / "seqA" / "groundtruth.txt"), str(tmp_path / "seqA" / "trajectory.txt"),
                    "-as", "--no_warnings", "--save_results", str(z)], check=True, capture_output=True)
    with zipfile.ZipFile(z) as f:
        assert row["ate_rmse_m"] == pytest.approx(json.loads(f.read("stats.json"))["rmse"], rel=1e-5)


def test_unscorable_sequence_is_reported_not_averaged(dataset, tmp_path):
    res = evaluate_sequences(active_tiny(seed=4), dataset, ["seqB"], small_cfg(), tmp_path)
    row = res["sequences"]["seqB"]
    assert row["keyframes"] == 2 and row.get("ate_rmse_m") is None and row["notes"][0].startswith("failed: only 2 keyframe(s) of 2 frames, ATE needs >= 3")
    assert res["mean"]["sequences_scored"] == 0 and res["mean"]["ate_rmse_m"] is None


def test_cli_exit_codes(dataset, tmp_path, capsys):
    from slamformer.checkpoint import save_model
    ckpt = save_model(active_tiny(seed=4), tmp_path / "model.safetensors")
    common = ["--quiet", "slam.image_width=42", "keyframes=all", "frontend_only=false",
              "reconstruction=false"]
    assert main(["--checkpoint", str(ckpt), "--dataset", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), *common]) == 2
    assert "no manifest" in capsys.readouterr().err
    assert main(["--checkpoint", str(ckpt), "--dataset", str(dataset), "--out", str(tmp_path / "o"), *common,
                 "sequences=[seqZ]"]) == 2
    assert "seqZ" in capsys.readouterr().err
    assert main(["--checkpoint", str(ckpt), "--dataset", str(dataset), "--out", str(tmp_path / "o"), *common,
                 "sequences=[seqB]"]) == 1
    assert main(["--checkpoint", str(ckpt), "--dataset", str(dataset), "--out", str(tmp_path / "o"), *common,
                 "keyframes=sometimes"]) == 2
    assert "Traceback" not in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")  # refused before any sequence runs
    assert main(["--checkpoint", str(ckpt), "--dataset", str(dataset), "--out", str(tmp_path / "afile"), *common]) == 2
    assert "afile: exists and is not a folder" in capsys.readouterr().err


def test_dataset_keyframes_take_the_marked_frames(tmp_path):
    frames = make_frames(6, np.random.default_rng(1), H=28, W=42)
    for i in (1, 4):
        frames[i].is_keyframe = False
    write_shard(tmp_path / "ds" / "shards" / "train-000000.tar", [("s", frames)], depth_format="npy")
    write_manifest(tmp_path / "ds", {"sequences": [{"id": "s", "shard": "train-000000.tar", "num_frames": 6}]})
    res = evaluate_sequences(active_tiny(seed=4), tmp_path / "ds", None, small_cfg(keyframes="dataset", reconstruction=False),
                             tmp_path / "out")
    assert res["sequences"]["s"]["keyframes"] == 4
    ts, _ = read_tum(tmp_path / "out" / "s" / "groundtruth.txt")
    np.testing.assert_allclose(ts, [0.0, 0.2, 0.3, 0.5])
