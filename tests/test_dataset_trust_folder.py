"""The plain-folder layout: one K line for a sequence whose images differ in size is refused
(the sequence skipped with the sizes and the fix) instead of converted with a K that is wrong
for some of its frames; per-frame K lines convert it, each frame with its own K."""
import cv2
import numpy as np

from convert_fixtures import read_back
from test_convert_generic import build_folder
from training.data.convert import convert_dataset


def test_one_K_for_images_of_different_sizes_is_refused(tmp_path):
    build_folder(tmp_path / "src", np.random.default_rng(43))
    seq = tmp_path / "src" / "a"
    # one centred K line for the 16x12 images, and frame "2" stored at 20x15: its principal
    # point is still near the centre, so nothing but the sizes tells that K is not its K
    (seq / "intrinsics.txt").write_text("20.0 20.0 7.5 5.5\n")
    cv2.imwrite(str(seq / "rgb" / "2.jpg"), cv2.resize(cv2.imread(str(seq / "rgb" / "2.jpg")), (20, 15)))
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out")
    assert [s["id"] for s in m["sequences"]] == ["folder-b"]
    (skip,) = [s for s in m["skipped"] if s["sequence_id"] == "folder-a"]
    assert str(seq / "intrinsics.txt") in skip["reason"]
    assert "1.jpg is 16x12" in skip["reason"] and "2.jpg is 20x15" in skip["reason"], skip["reason"]
    # per-frame K lines say which K belongs to which size: converted, each frame with its own K
    scale = {"1": 1.0, "2": 1.25, "10": 1.0}
    (seq / "intrinsics.txt").write_text("".join(f"{stem} {20 * f} {20 * f} {7.5 * f + (f - 1) / 2} {5.5 * f + (f - 1) / 2}\n"
                                                for stem, f in scale.items()))
    m = convert_dataset("folder", tmp_path / "src", tmp_path / "out2")
    entry = [s for s in m["sequences"] if s["id"] == "folder-a"][0]
    assert entry["sizes_vary"] is True and entry["bad_frames"] == {"missing_file": 1}  # "3" has no depth
    _, seqs = read_back(tmp_path / "out2")
    got = [(f.info["source_name"], f.rgb.shape[:2], f.K) for _, f in seqs["folder-a"]]
    assert [(n, shape) for n, shape, _ in got] == [("1", (12, 16)), ("2", (15, 20)), ("10", (12, 16))]
    for name, _, K_stored in got:  # pixel centres at integers: c' = f c + (f - 1) / 2
        f = scale[name]
        want = np.array([[20 * f, 0, 7.5 * f + (f - 1) / 2], [0, 20 * f, 5.5 * f + (f - 1) / 2], [0, 0, 1]])
        np.testing.assert_allclose(K_stored, want, atol=1e-12)
