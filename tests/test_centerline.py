import numpy as np
import pytest

from rodservo.bench.centerline import errors, make_frame
from rodservo.controller.perception import centerline as cl
from rodservo.geometry import polyline_length
from rodservo.sim.camera import SimCameraConfig


def _mask(img, t=120):
    return (img.max(axis=2) <= t).astype(np.uint8)


@pytest.mark.parametrize("kind", ["straight", "bent", "s_shape", "strong", "random"])
def test_som_accuracy_order_ends(kind):
    rng = np.random.default_rng(["straight", "bent", "s_shape", "strong", "random"].index(kind) + 11)
    img, rod, truth = make_frame(kind, "noise", rng)
    pts = cl.som_centerline(_mask(img), 50)
    assert pts.shape == (50, 2)
    mean, worst, end, oriented = errors(pts, rod, truth)
    assert mean < 1.0 and worst < 4.0 and end < 2.0
    assert pts[0, 0] >= pts[-1, 0]  # cold start: larger-u end first
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert seg.std() / seg.mean() < 0.02  # equal arc-length spacing
    assert abs(polyline_length(pts) - 500.0) < 6.0


def test_warm_start_keeps_order_and_accuracy():
    rng = np.random.default_rng(5)
    img, rod, truth = make_frame("s_shape", "clean", rng)
    cold = cl.som_centerline(_mask(img), 50)
    rev = cold[::-1].copy()
    warm = cl.som_centerline(_mask(img), 50, init=rev)
    assert np.linalg.norm(warm[0] - rev[0]) < 3.0  # the order of init is kept
    mean, worst, end, _ = errors(warm, rod, truth)
    assert mean < 1.0 and worst < 4.0 and end < 2.0


def test_offset_for_crops():
    img, rod, truth = make_frame("bent", "clean", np.random.default_rng(2))
    m = _mask(img)
    full = cl.som_centerline(m, 50)
    crop = cl.som_centerline(m[50:, 20:], 50, offset=(20, 50))
    assert np.abs(full - crop).max() < 0.5


@pytest.mark.parametrize("offset", [(0, 0), (20, 50), (20.5, 50.25)])
def test_the_end_correction_reads_the_same_pixels_from_the_mask_as_from_the_points(offset):
    """`som_fit(..., mask=, offset=)` looks up the pixels near each end in the mask; the chain is the
    one it gives from the points alone (in raster order, and shuffled), cold and warm, for integer
    offsets and fractional ones (where it reads the points instead)."""
    img, rod, truth = make_frame("strong", "noise", np.random.default_rng(7))
    m = _mask(img)[50:, 20:].copy()
    pts = cl.mask_points(m, offset)
    shuffled = pts[np.random.default_rng(1).permutation(len(pts))]
    cold = cl.som_fit(pts, 50)
    assert np.array_equal(cl.som_fit(pts, 50, mask=m, offset=offset).points, cold.points)
    init = cold.points + 1.5
    warm = cl.som_fit(pts, 50, init, occlusion=True)
    assert np.array_equal(cl.som_fit(pts, 50, init, occlusion=True, mask=m, offset=offset).points, warm.points)
    pooled_the_same = cl.som_fit(shuffled, 50, init, occlusion=True, max_samples=10 ** 6).points
    assert np.abs(pooled_the_same - cl.som_fit(pts, 50, init, occlusion=True, max_samples=10 ** 6,
                                               mask=m, offset=offset).points).max() < 1e-3


def test_orient_chain_by_marker():
    p = np.stack([np.linspace(0, 100, 10), np.zeros(10)], axis=1)
    assert cl.orient_chain(p, (105, 0))[0, 0] == 100
    assert cl.orient_chain(p, (-5, 0))[0, 0] == 0


def test_self_intersection_and_turn():
    t = np.linspace(-np.pi, np.pi, 60)
    loop = np.stack([20 * t - 50 * np.sin(t), 50 * np.cos(t)], axis=1)  # prolate cycloid: one loop
    assert cl.chain_self_intersects(loop)
    assert cl.chain_self_intersects(np.array([[0, 0], [10, 0], [10, 10], [5, -5]], float))
    assert not cl.chain_self_intersects(np.stack([t, np.sin(t)], axis=1))
    assert cl.max_turn_deg(np.array([[0, 0], [10, 0], [0, 0.5]])) > 170


def test_reference_methods_run():
    img, rod, truth = make_frame("bent", "clean", np.random.default_rng(3))
    m = _mask(img)
    sk = cl.skeleton_centerline(m, 50)
    assert errors(sk, rod, truth)[0] < 1.0
    ps = cl.som_per_sample(m, 50, steps=3000)
    assert ps.shape == (50, 2) and errors(ps, rod, truth)[0] < 3.0
    c = cl.competitive_learning(m, 50, steps=3000, start=truth[0])
    assert c.shape == (50, 2)


def test_zhang_suen_thins_a_bar():
    m = np.zeros((20, 60), np.uint8)
    m[8:13, 5:55] = 1
    sk = cl.zhang_suen_thinning(m)
    assert sk[:, 20:40].sum(axis=0).max() == 1  # one pixel wide
    assert sk.sum() > 30


def test_assess_verdicts():
    img, rod, truth = make_frame("bent", "clean", np.random.default_rng(4))
    fit = cl.som_fit(cl.mask_points(_mask(img)), 50)
    ok, reason, conf = cl.assess_centerline(fit, expected_length=500.0, expected_half_width=4.0)
    assert ok and reason == "" and 0 < conf <= 1
    ok, reason, _ = cl.assess_centerline(fit, expected_length=700.0)
    assert not ok and "length" in reason
    ok, reason, _ = cl.assess_centerline(fit, expected_length=500.0, previous=fit.points + 40.0)
    assert not ok and "jump" in reason


def test_empty_mask_raises():
    with pytest.raises(ValueError):
        cl.som_centerline(np.zeros((10, 10), np.uint8))


def test_right_marker_orientation():
    img, rod, truth = make_frame("bent", "clean", np.random.default_rng(6))
    m = _mask(img)
    left_end = truth[-1]
    pts = cl.som_centerline(m, 50, right_marker=left_end + (-30.0, 0.0))
    assert np.hypot(*(pts[0] - left_end)) < 2.0  # first point = the end nearest the given marker


def test_bench_centerline_smoke(tmp_path, capsys):
    import argparse
    import json

    from rodservo.bench import centerline as bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    out = tmp_path / "b.json"
    args = p.parse_args(["--frames", "1", "--skip-slow", "--repeat", "1", "--json", str(out)])
    assert bench.run(args) == 0
    data = json.loads(out.read_text())
    assert data["methods"]["som_cold"]["mean_px"] < 1.0 and not data["invalid"]
    assert "som_warm" in capsys.readouterr().out


def test_bench_centerline_frames_without_markers(tmp_path, monkeypatch, capsys):
    """A frame whose markers are not found (no ROI, no mask) is counted invalid and left out of the
    method comparison; the bench used to fail on it (TypeError: the missing ROI was indexed)."""
    import argparse
    import json

    from rodservo.bench import centerline as bench

    # markers drawn in the rod's own dark colour: the pipeline finds no red marker
    monkeypatch.setattr(bench, "SimCameraConfig", lambda: SimCameraConfig(marker_color=[40, 40, 40]))
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    out = tmp_path / "b.json"
    args = p.parse_args(["--frames", "1", "--skip-slow", "--repeat", "1", "--sequence", "0", "--json", str(out)])
    assert bench.run(args) == 0
    data = json.loads(out.read_text())
    assert data["methods"] == {}
    cold = [line for line in data["invalid"] if "(cold): markers:" in line]
    assert len(cold) == len(bench.SHAPES)
    assert "invalid:" in capsys.readouterr().out


def _self_intersects_all_pairs(points) -> bool:
    """chain_self_intersects's exact test on every pair of non-adjacent segments (no box pre-filter)."""
    p = np.asarray(points, float)
    n = len(p) - 1
    if n < 3:
        return False
    i, j = np.triu_indices(n, k=2)
    return cl._segments_cross(p, i, j)


def test_self_intersection_with_the_box_prefilter_is_the_all_pairs_test():
    """Random walks, chains on an integer grid (segments touching, collinear) and wavy chains."""
    from rodservo.controller.perception.centerline import chain_self_intersects

    rng = np.random.default_rng(0)
    hits = 0
    for k in range(3000):
        m = int(rng.integers(2, 60))
        if k % 3 == 0:
            p = np.cumsum(rng.normal(0, 5, (m, 2)), axis=0)
        elif k % 3 == 1:
            p = np.round(rng.random((m, 2)) * 20)
        else:
            t = np.linspace(0, 1, m)
            p = np.stack([300 * t + rng.normal(0, 2, m), 80 * np.sin(rng.uniform(1, 12) * t)], axis=1)
        want = _self_intersects_all_pairs(p)
        hits += want
        assert chain_self_intersects(p) == want, p
    assert 500 < hits < 2500  # both outcomes well represented
