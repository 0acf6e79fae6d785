"""training.evaluate's per-sequence recording (`recording=true`): OUT/<sequence>/recording.rrd
beside trajectory.txt and groundtruth.txt, read back with rerun's reader: the run's final
keyframe poses equal trajectory.txt, `evaluation/groundtruth` equals groundtruth.txt, and
`evaluation/estimate` is the estimate under the ATE's own Sim(3) (skips without rerun-sdk); asking
for it without rerun-sdk, or for the runner's own viewer, is one line and exit 2."""
import sys

import numpy as np
import pytest

from _model_helpers import active_tiny
from data_fixtures import make_dataset
from slamformer import metrics
from slamformer.core.viewer import latest, pose_of, rerun_available
from slamformer.slam.outputs import read_tum
from test_eval_cli import small_cfg
from training.evaluate import evaluate_sequences, main

needs_rerun = pytest.mark.skipif(not rerun_available(), reason="rerun-sdk is not installed (the viz extra: "
                                                                "pip install -e '.[viz]')")


# the module-scoped recordings are made once, on one worker
pytestmark = pytest.mark.xdist_group("viewer_eval")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("evalrec") / "ds", {"seqA": 6}, seqs_per_shard=1)


@needs_rerun
def test_recording_per_sequence_reads_back(dataset, tmp_path):
    from slamformer.core.viewer import read_recording
    cfg = small_cfg(recording=True, reconstruction=False)
    row = evaluate_sequences(active_tiny(seed=4), dataset, ["seqA"], cfg, tmp_path)["sequences"]["seqA"]
    rrd = tmp_path / "seqA" / "recording.rrd"
    rows = read_recording(rrd)
    _, est = read_tum(tmp_path / "seqA" / "trajectory.txt")
    _, gt = read_tum(tmp_path / "seqA" / "groundtruth.txt")
    n = row["keyframes"]
    assert n == len(est) == 6 and len(rows["/world/camera/image"]) == n
    for k in range(n):
        np.testing.assert_allclose(pose_of(latest(rows[f"/world/keyframes/kf_{k:06d}"]))[:3, 3], est[k, :3, 3],
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(pose_of(latest(rows[f"/evaluation/groundtruth/kf_{k:06d}"])), gt[k], atol=1e-5)
    aligned = metrics.apply_sim3_to_poses(metrics.ate(gt, est)["sim3"], est)
    got = np.stack([pose_of(latest(rows[f"/evaluation/estimate/kf_{k:06d}"])) for k in range(n)])
    np.testing.assert_allclose(got, aligned, atol=1e-4)
    np.testing.assert_allclose(np.asarray(latest(rows["/evaluation/groundtruth"])["LineStrips3D:strips"][0]),
                               gt[:, :3, 3], atol=1e-5)
    # the aligned estimate is what the ATE measures: its RMS distance from the GT positions
    ate = np.sqrt(np.mean(np.sum((got[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1)))
    assert ate == pytest.approx(row["ate_rmse_m"], rel=1e-4)


def test_recording_without_rerun_is_one_line(dataset, tmp_path, capsys, monkeypatch):
    from slamformer.checkpoint import save_model
    ckpt = save_model(active_tiny(seed=4), tmp_path / "model.safetensors")
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    rc = main(["--checkpoint", str(ckpt), "--dataset", str(dataset), "--out", str(tmp_path / "out"), "--quiet",
               "recording=true", "slam.image_width=42", "keyframes=all"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "rerun-sdk" in err and ".[viz]" in err, err
    assert len(err.strip().splitlines()) == 1
    rc = main(["--checkpoint", str(ckpt), "--dataset", str(dataset), "--out", str(tmp_path / "out"), "--quiet",
               "slam.viewer=rerun"])
    err = capsys.readouterr().err
    assert rc == 2 and "recording=true" in err, err
