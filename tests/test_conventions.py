"""ctjax.conventions against closed forms and brute force."""

import numpy as np
import pytest

from ctjax import conventions as C


def test_pixel_round_trip_and_closed_form():
    rng = np.random.default_rng(0)
    w, h = 96, 64
    xy = rng.uniform(-1, 1, (50, 8, 2))
    px = C.xy_to_px(xy, w, h)
    np.testing.assert_array_equal(px[..., 0], (xy[..., 0] + 1) / 2 * w)  # the paper's u = (x + 1) / 2 * W
    np.testing.assert_array_equal(px[..., 1], (xy[..., 1] + 1) / 2 * h)
    back = C.px_to_xy(px, w, h)
    np.testing.assert_allclose(back, xy, rtol=0, atol=4 * np.finfo(np.float64).eps)  # two roundings each way
    np.testing.assert_array_equal(C.px_to_xy([[0, 0], [w, h], [w / 2, h / 2]], w, h), [[-1, -1], [1, 1], [0, 0]])


def test_start_is_bottom_centre_pixel():
    for s in (16, 64, 128):
        u, v = C.xy_to_px(C.start_xy(s).astype(np.float64), s, s)
        assert u == s / 2 and abs(v - (s - 0.5)) < 1e-4 * s  # float32 start


def test_resample_even_arc_length():
    rng = np.random.default_rng(1)
    for _ in range(20):
        p = np.cumsum(rng.uniform(-5, 5, (rng.integers(2, 12), 2)), 0)
        q = C.resample_polyline(p, 8)
        np.testing.assert_allclose(q[[0, -1]], p[[0, -1]], atol=1e-9)
        # every resampled point lies on the polyline at arc length k L / 7 (brute force: walk the segments)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        total = seg.sum()
        for k, point in enumerate(q):
            s, i = k * total / 7, 0
            while i < len(seg) - 1 and s > seg[i]:
                s -= seg[i]
                i += 1
            want = p[i] + (p[i + 1] - p[i]) * min(s / seg[i], 1.0) if seg[i] > 0 else p[i]
            np.testing.assert_allclose(point, want, atol=1e-8 * max(1.0, total))
    np.testing.assert_array_equal(C.resample_polyline([[3.0, 4.0]], 5), np.tile([3.0, 4.0], (5, 1)))
    np.testing.assert_array_equal(C.resample_polyline([[3.0, 4.0], [3.0, 4.0]], 3), np.tile([3.0, 4.0], (3, 1)))


def test_snap_to_free_brute_force():
    rng = np.random.default_rng(2)
    for _ in range(30):
        cost = (rng.uniform(size=(12, 9)) < 0.6).astype(np.float32) * 1e6
        pt = rng.uniform([0, 0], [9, 12])
        got, snapped = C.snap_to_free(cost, pt, 1e6)
        free = [(c + 0.5, r + 0.5) for r in range(12) for c in range(9) if cost[r, c] < 1e6]
        if not free:
            assert got is None and snapped
            continue
        if cost[int(pt[1]), int(pt[0])] < 1e6:
            assert not snapped and np.array_equal(got, pt)
            continue
        d = [(x - pt[0]) ** 2 + (y - pt[1]) ** 2 for x, y in free]
        assert snapped and np.allclose(got, free[int(np.argmin(d))])


@pytest.mark.parametrize("s, g, want", [(False, False, C.OK), (True, False, C.START_SNAPPED),
                                        (False, True, C.GOAL_SNAPPED), (True, True, C.BOTH_SNAPPED)])
def test_snapped_status(s, g, want):
    assert C.snapped_status(s, g) == want and want in C.STATUS_NAMES and want not in C.NO_TRACE_STATUS


def test_straight_line_endpoints():
    goal = np.array([[0.5, -0.5], [-1.0, 0.2]], np.float32)
    line = np.asarray(C.straight_line(goal, 8, 64, has_pose_B=np.array([True, False])))
    np.testing.assert_allclose(line[:, 0], np.tile(C.start_xy(64), (2, 1)))
    np.testing.assert_allclose(line[0, -1], goal[0], atol=1e-6)
    np.testing.assert_allclose(line[1, -1], [0, 0], atol=1e-6)
    d = np.diff(line, axis=1)
    np.testing.assert_allclose(d, np.broadcast_to(d[:, :1], d.shape), atol=1e-6)  # evenly spaced
