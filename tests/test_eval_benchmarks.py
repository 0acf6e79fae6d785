"""`training.evaluate --benchmark`: a raw TUM RGB-D download (a fixture written in the layout
with known poses) converted and scored with the paper's protocol, beside the paper's Table 1:
ground truth read back equals the poses written, the ATE equals `evo_ape tum GT EST -as` on the
written TUM files, sequences missing from the download are listed and keep the mean's ratio to
the paper undefined, and --runs repeats give a mean and a standard deviation."""
from __future__ import annotations

import json

import numpy as np
import pytest

from _model_helpers import active_tiny
from slamformer.slam.outputs import read_tum
from test_convert_generic import build_tum
from test_eval_metrics import evo_number
from training.evaluate import main
from training.paper_benchmarks import BENCHMARKS, aggregate, results_markdown


# Its module-scoped fixture is built once: the file's tests stay on one xdist worker (`make test`).
pytestmark = pytest.mark.xdist_group("eval_benchmarks")


@pytest.fixture(scope="module")
def tum_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bench")
    exp = build_tum(tmp / "raw", np.random.default_rng(3))
    from slamformer.checkpoint import save_model
    ckpt = save_model(active_tiny(seed=2), tmp / "model.safetensors")
    out = tmp / "out"
    rc = main(["--benchmark", "tum", "--root", str(tmp / "raw"), "--checkpoint", str(ckpt), "--out", str(out),
               "--runs", "2", "--quiet", "slam.image_width=42", "keyframes=all", "num_points=500"])
    return rc, out, exp


@pytest.mark.slow
def test_the_paper_protocol_scores_what_the_download_holds(tum_run):
    rc, out, exp = tum_run
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert list(res["sequences"]) == ["xyz"]  # the one fr1 sequence of Table 1 in the download
    assert set(res["missing"]) == set(BENCHMARKS["tum"].sequences) - {"xyz"}
    row = res["sequences"]["xyz"]
    assert row["paper_ate_m"] == 0.011 and res["mean"]["paper_ate_m"] == 0.039
    assert res["mean"]["ate_ratio_to_paper"] is None  # not over the paper's full list
    # ground truth as read back = the poses the download holds (axes, units, timestamps)
    sid = "tum-rgbd_dataset_freiburg1_xyz"
    for k in range(2):
        ts, gt = read_tum(out / f"run-{k}" / sid / "groundtruth.txt")
        want = exp.sequences[sid]
        np.testing.assert_allclose(ts, [f["timestamp"] for f in want][: len(ts)], rtol=0, atol=1e-6)
        np.testing.assert_allclose(gt, np.stack([f["cam2world"] for f in want])[: len(ts)], atol=1e-6)
        ts_e, est = read_tum(out / f"run-{k}" / sid / "trajectory.txt")
        assert np.array_equal(ts_e, ts)
        run = json.loads((out / f"run-{k}" / "results.json").read_text())["sequences"][sid]
        gt_file, est_file = out / f"run-{k}" / sid / "groundtruth.txt", out / f"run-{k}" / sid / "trajectory.txt"
        assert run["ate_rmse_m"] == pytest.approx(evo_number("evo_ape", gt_file, est_file), rel=1e-6, abs=1e-9)
    # two runs on a CPU are identical: mean = each, standard deviation 0
    assert row["ate_rmse_m"] == pytest.approx(run["ate_rmse_m"], rel=1e-12) and row["ate_rmse_m_std"] == 0.0
    assert row["ate_all_frames_rmse_m"] is not None  # the second column: every input frame's pose
    md = (out / "results.md").read_text()
    assert "| xyz | " in md and "0.011" in md and "| **mean** |" in md and "Table 1" in md
    assert "Not in `--root`" in md and "desk2" in md
    assert row["stage_fps"] and any(v and v > 0 for v in row["stage_fps"].values())  # FPS per stage


def test_the_ratio_and_reconstruction_columns_follow_the_table():
    """aggregate + results_markdown on hand-made run results: Replica in cm beside Table 5."""
    bench = BENCHMARKS["replica"]
    chosen = {n: sid for n, sid in bench.sequences.items()}
    runs = [{"sequences": {sid: {"ate_rmse_m": 0.06, "accuracy_m": 0.024, "completion_m": 0.0186, "chamfer_m": 0.0213,
                                 "fps": 10.0, "keyframes": 5, "frames": 50} for sid in chosen.values()}}]
    res = aggregate(bench, chosen, [], runs)
    assert res["sequences"]["room0"]["accuracy_m"] == pytest.approx(2.4)  # metres -> the table's cm
    assert res["sequences"]["room0"]["ate_ratio_to_paper"] == pytest.approx(2.0)
    assert res["mean"]["ate_ratio_to_paper"] == pytest.approx(0.06 / 0.030)
    md = results_markdown(res)
    assert "Acc (cm)" in md and "2.40 / 1.86" in md and "| **mean** |" in md


def test_bad_benchmark_inputs_are_one_line(tmp_path, capsys):
    from slamformer.checkpoint import save_model
    ckpt = save_model(active_tiny(seed=2), tmp_path / "m.safetensors")
    assert main(["--benchmark", "tum", "--checkpoint", str(ckpt), "--out", str(tmp_path / "o")]) == 2
    assert "--root" in capsys.readouterr().err
    assert main(["--benchmark", "tum", "--root", str(tmp_path / "nope"), "--checkpoint", str(ckpt),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and "Traceback" not in err
    (tmp_path / "empty").mkdir()
    assert main(["--benchmark", "tum", "--root", str(tmp_path / "empty"), "--checkpoint", str(ckpt),
                 "--out", str(tmp_path / "o1")]) == 2
    assert "not a tum layout" in capsys.readouterr().err
    build_tum(tmp_path / "raw", np.random.default_rng(5))
    assert main(["--benchmark", "tum", "--root", str(tmp_path / "raw"), "--checkpoint", str(ckpt),
                 "--out", str(tmp_path / "o2"), "sequences=[nosuch]"]) == 2
    err = capsys.readouterr().err
    assert "nosuch" in err and "360" in err and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize("name", ["7scenes", "replica"])
def test_7scenes_and_replica_from_their_raw_layouts(tmp_path, name):
    """A download with two of the table's sequences (and, for 7-Scenes, a seq-02 that is not
    converted): those two scored, beside the table, ground truth = the poses written; Replica's
    reconstruction in cm beside Table 5."""
    from slamformer.checkpoint import save_model
    from test_convert_benchmarks import write_7scenes_seq, write_replica_scene

    rng = np.random.default_rng(11)
    raw = tmp_path / "raw"
    written = {}
    if name == "7scenes":
        for scene in ("chess", "fire"):
            written[f"7scenes-{scene}-seq-01"] = write_7scenes_seq(raw / scene / "seq-01", rng, 4, size=(32, 24))
        write_7scenes_seq(raw / "chess" / "seq-02", rng, 4, size=(32, 24))
    else:
        for scene in ("room0", "office1"):
            written[f"replica-{scene}"] = write_replica_scene(raw / scene, rng, 4, size=(60, 34))
    ckpt = save_model(active_tiny(seed=2), tmp_path / "m.safetensors")
    out = tmp_path / "out"
    rc = main(["--benchmark", name, "--root", str(raw), "--checkpoint", str(ckpt), "--out", str(out), "--quiet",
               "slam.image_width=42", "keyframes=all", "num_points=300", "gt_points_per_keyframe=300"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    table = {"7scenes": ("chess", "fire"), "replica": ("room0", "office1")}[name]
    assert list(res["sequences"]) == list(table)
    manifest = json.loads((out / "data" / "manifest.json").read_text())
    assert sorted(s["id"] for s in manifest["sequences"]) == sorted(written)  # seq-02 not converted
    for short, sid in zip(table, written):
        row = res["sequences"][short]
        assert row["paper_ate_m"] == BENCHMARKS[name].ate[short] and row["ate_rmse_m"] is not None
        _, gt = read_tum(out / "run-0" / sid / "groundtruth.txt")
        want = np.stack([f["cam2world"] for f in written[sid]])
        np.testing.assert_allclose(gt, want[: len(gt)], atol=1e-6)
        assert row["accuracy_m"] is not None  # both report reconstruction
    if name == "replica":
        run = json.loads((out / "run-0" / "results.json").read_text())["sequences"]["replica-room0"]
        assert res["sequences"]["room0"]["accuracy_m"] == pytest.approx(100 * run["accuracy_m"])  # cm
        assert "2.40 / 1.86" in (out / "results.md").read_text()
