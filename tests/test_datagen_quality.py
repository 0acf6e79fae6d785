"""datagen.quality: the per-frame and per-pair numbers against hand-computed values."""
import numpy as np

from datagen.quality import frame_depth_stats, grey_std, pair_motion, summarize_quality, SequenceQuality
from datagen.trajectory import look_rotation


def test_frame_depth_stats_and_grey_std():
    d = np.zeros((4, 5), np.float32)  # 20 pixels: 5 invalid, 5 at 0.3 m, 10 at 2 m
    d[0] = 0.0
    d[1] = 0.3
    d[2:] = 2.0
    med, near, valid = frame_depth_stats(d)
    assert med == 2.0 and near == 5 / 20 and valid == 15 / 20
    assert np.isnan(frame_depth_stats(np.zeros((3, 3)))[0])
    assert grey_std(np.full((4, 4, 3), 77, np.uint8)) == 0.0
    img = np.zeros((2, 1, 3), np.uint8)
    img[1] = 255  # half black, half white: luma 0 and 255, std 127.5
    assert np.isclose(grey_std(img), 127.5, atol=0.01)


def test_pair_motion_rotation_step_and_backwards():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, :3, :3] = look_rotation(np.radians([0.0, 2.0, 5.0]), 0.0, 0.0)
    T[:, 2, 3] = [0.0, 0.1, 0.05]  # forward 0.1, then back 0.05
    planned = np.tile(np.eye(4), (3, 1, 1))
    planned[:, 2, 3] = [0.0, 0.1, 0.2]
    rot, step, back = pair_motion(T, planned)
    assert np.allclose(rot, [2.0, 3.0]) and np.allclose(step, [0.1, 0.05]) and back.tolist() == [False, True]


def test_summary_shares():
    s = SequenceQuality("a", "house", 4, np.array([0.4, 1.0, 2.0, 3.0]), np.array([0.3, 0.0, 0.1, 0.26]),
                        np.array([5.0, 20, 30, 40]), np.array([1.0, 2.0, 3.0]), np.array([0.04, 0.1, 0.25]),
                        np.array([False, False, True]), {"rejections": {"blank": 2}, "dropped_keyframes": {"blank": 1}})
    out = summarize_quality([s])
    assert out["median_depth_under_0.5m_share"] == 0.25 and out["quarter_pixels_under_0.5m_share"] == 0.5
    assert out["blank_frames"] == 1 and out["walk_backwards"] == 1
    assert np.isclose(out["walk_step_in_0.05_0.2_share"], 1 / 3) and out["walk_rotation_deg"]["median"] == 2.0
    assert out["regions_per_sequence"] == {"house": {"median": 4.0, "min": 4, "max": 4}}
    assert out["rejections"] == {"blank": 2} and out["dropped_keyframes"] == {"blank": 1}
