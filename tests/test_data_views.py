"""View sampling: ordered subsequences with bounded random strides, unordered covisible subsets."""
import numpy as np
import pytest

from training.data.views import ordered_views, sample_views, unordered_views


@pytest.mark.parametrize("num_frames,num_views,max_interval", [(12, 12, 5), (40, 12, 3), (200, 12, 8), (30, 4, 20), (5, 1, 3)])
def test_ordered_views_strides_bounded_and_inside(num_frames, num_views, max_interval):
    rng = np.random.default_rng(0)
    strides_seen = set()
    for _ in range(300):
        v = ordered_views(num_frames, num_views, max_interval, rng)
        assert len(v) == num_views
        assert 0 <= v[0] and v[-1] < num_frames
        d = np.diff(v)
        assert (d >= 1).all() and (d <= max_interval).all()
        strides_seen.update(d.tolist())
    if num_frames > 2 * num_views and num_views > 1 and max_interval > 1:
        assert len(strides_seen) > 1  # strides are random, not a fixed step


def test_ordered_views_cover_the_whole_sequence():
    rng = np.random.default_rng(1)
    starts, ends = set(), set()
    for _ in range(2000):
        v = ordered_views(30, 4, 3, rng)
        starts.add(v[0])
        ends.add(v[-1])
    assert 0 in starts and 29 in ends


def test_unordered_views_distinct_within_window_and_shuffled():
    rng = np.random.default_rng(2)
    unsorted = 0
    for _ in range(300):
        v = unordered_views(100, 6, 4, rng)
        assert len(set(v)) == 6 and min(v) >= 0 and max(v) < 100
        assert max(v) - min(v) <= 5 * 4  # the window an ordered draw could span
        unsorted += v != sorted(v)
    assert unsorted > 200


def test_sample_views_mixes_both_kinds_by_probability():
    rng = np.random.default_rng(3)
    draws = [sample_views(60, 8, 4, 0.3, rng) for _ in range(2000)]
    frac_unsorted = np.mean([d != sorted(d) for d in draws])
    # An unordered draw of 8 is sorted with chance 1/8!, so this is ~ the unordered share.
    assert 0.25 < frac_unsorted < 0.35
    assert all(d == sorted(d) for d in (sample_views(60, 8, 4, 0.0, rng) for _ in range(200)))


def test_too_short_sequence_is_an_error():
    with pytest.raises(ValueError, match="cannot give 12"):
        ordered_views(10, 12, 4, np.random.default_rng(0))
