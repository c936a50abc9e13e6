"""Occlusion tolerance of the image pipeline: a rod partly hidden by a hand or a tool keeps a
valid, continuous centerline bridged from the previous chain, with a confidence that says how
much of it was seen; cuts, long gaps and cold starts stay invalid (or low confidence)."""
import argparse

import cv2
import numpy as np
import pytest

from rodservo.bench import occlusion as bench
from rodservo.bench.centerline import errors, markers_for, point_to_polyline
from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.centerline import mask_points, som_fit
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.sim.camera import SimCameraConfig, render_px

STYLE = SimCameraConfig(noise_std=3.0)
MIN_CONF = PerceptionConfig().min_confidence


def _warm_pipe(prev, cfg=None):
    pipe = ImagePipeline(cfg or PerceptionConfig(), 640, 480)
    r0 = pipe.extract(prev)
    assert r0.valid and r0.confidence == pytest.approx(1.0) and r0.support == 1.0
    return pipe


@pytest.mark.parametrize("shape", bench.SHAPES)
@pytest.mark.parametrize("place", bench.PLACES)
@pytest.mark.parametrize("kind", bench.KINDS)
@pytest.mark.parametrize("level", [0.1, 0.2])
def test_partly_hidden_rod_stays_valid_continuous_and_on_the_tips(shape, place, kind, level):
    prev, img, img2, rod, truth = bench.occluded_case(shape, level, place, kind, np.random.default_rng(11))
    pipe = _warm_pipe(prev)
    res = pipe.extract(img)
    assert res.valid, res.reason
    mean, worst, end, oriented = errors(res.points, rod, truth)
    assert oriented and mean < 0.6 and worst < 3.0 and end < 3.0
    # continuous: no big step between consecutive points (equal arc-length spacing kept)
    step = np.linalg.norm(np.diff(res.points, axis=0), axis=1)
    assert step.max() < 1.5 * np.median(step)
    assert res.support == pytest.approx(1.0 - level, abs=0.05)
    assert res.confidence == pytest.approx(1.0 - level, abs=0.06)
    if level >= 0.2:
        assert res.confidence < MIN_CONF  # the loop holds
    # the occluder stays for a second (the loop holds, the rod is still): no drift
    for j in range(30):
        res = pipe.extract(img2 if j % 2 == 0 else img)
        assert res.valid, res.reason
    mean, worst, end, _ = errors(res.points, rod, truth)
    assert mean < 0.8 and worst < 4.0 and end < 4.0


def test_confidence_is_one_unoccluded_and_the_default_threshold_sits_between_10_and_20_percent():
    confs = {}
    for level in (0.0, 0.1, 0.2):
        prev, img, _, _, _ = bench.occluded_case("bent", level, "middle", "disc", np.random.default_rng(4))
        confs[level] = _warm_pipe(prev).extract(img).confidence
    assert confs[0.0] == pytest.approx(1.0)
    assert confs[0.2] < MIN_CONF < confs[0.1] < confs[0.0]


def test_the_hand_leaving_restores_full_confidence():
    prev, img, _, rod, truth = bench.occluded_case("s_shape", 0.2, "middle", "hand", np.random.default_rng(2))
    pipe = _warm_pipe(prev)
    for _ in range(10):
        assert pipe.extract(img).valid
    res = pipe.extract(prev)
    assert res.valid and res.confidence > 0.95 and res.support == 1.0


def _cut_image(rod, gap_px=40):
    """The rod really cut in two: the table shows in the gap."""
    n = len(rod)
    img = render_px(640, 480, STYLE, rod[: n // 2 - gap_px // 2], markers_for(rod, 30.0),
                    rng=np.random.default_rng(0))
    from rodservo.sim.camera import draw_rod_px

    draw_rod_px(img, rod[n // 2 + gap_px // 2:], STYLE.rod_width_px, STYLE.rod_color)
    return img


def test_a_real_cut_stays_invalid_even_when_the_previous_chain_bridges_it():
    prev, img, _, rod, truth = bench.occluded_case("bent", 0.0, "middle", "disc", np.random.default_rng(3))
    pipe = _warm_pipe(prev)
    res = pipe.extract(_cut_image(rod))
    assert not res.valid and "table shows" in res.reason, res.reason


def test_cut_rod_without_previous_chain_is_invalid():
    prev, img, _, rod, truth = bench.occluded_case("bent", 0.1, "middle", "hand", np.random.default_rng(3))
    res = ImagePipeline(PerceptionConfig(), 640, 480).extract(img)  # cold: nothing to bridge the gap with
    assert not res.valid and "pieces" in res.reason, res.reason


@pytest.mark.parametrize("place", ["middle", "end"])
def test_a_gap_much_longer_than_allowed_is_invalid(place):
    prev, img, _, rod, truth = bench.occluded_case("bent", 0.4, place, "hand", np.random.default_rng(5))
    res = _warm_pipe(prev).extract(img)
    assert not res.valid, f"{res.confidence}"


def test_occlusion_tolerance_off_gives_the_old_verdict():
    cfg = PerceptionConfig()
    cfg.validity.max_hidden_fraction = 0.0
    prev, img, _, rod, truth = bench.occluded_case("straight", 0.1, "middle", "disc", np.random.default_rng(1))
    res = _warm_pipe(prev, cfg).extract(img)
    assert not res.valid and ("pieces" in res.reason or "gap" in res.reason), res.reason


@pytest.mark.parametrize("level", [0.05, 0.1, 0.2])
def test_cold_start_with_a_hidden_end_is_invalid_once_the_sizes_are_learned(level):
    prev, img, _, rod, truth = bench.occluded_case("s_shape", level, "end", "disc", np.random.default_rng(6))
    pipe = _warm_pipe(prev)
    pipe.reset()  # cold start, learned sizes kept (as after a long hold or a gripper jump)
    res = pipe.extract(img)
    assert not res.valid or res.confidence < MIN_CONF, (res.reason, res.confidence)
    if not res.valid:
        assert "end" in res.reason or "length" in res.reason, res.reason


def test_cold_start_with_a_hidden_middle_is_never_a_confident_guess():
    for seed in range(4):
        prev, img, _, rod, truth = bench.occluded_case("bent", 0.2, "middle", "disc", np.random.default_rng(seed))
        pipe = _warm_pipe(prev)
        pipe.reset()
        res = pipe.extract(img)
        assert not res.valid or res.confidence < MIN_CONF


def test_sizes_are_not_learned_from_an_occluded_frame():
    prev, img, _, rod, truth = bench.occluded_case("bent", 0.2, "middle", "disc", np.random.default_rng(8))
    cfg = PerceptionConfig(expected_length_px=500.0)
    pipe = ImagePipeline(cfg, 640, 480)
    assert pipe.extract(prev).valid
    pipe.expected_half_width = None
    pipe.expected_end_marker = None
    res = pipe.extract(img)
    assert res.valid and res.support < 1.0
    assert pipe.expected_half_width is None and pipe.expected_end_marker is None


def test_som_fit_holds_hidden_nodes_on_the_previous_chain():
    rod = np.stack([np.linspace(100, 540, 300), 240 + 40 * np.sin(np.linspace(0, np.pi, 300))], 1)
    img = render_px(640, 480, SimCameraConfig(), rod, [])
    mask = cv2.inRange(img, (0, 0, 0), (120, 120, 120))
    pts = mask_points(mask)
    prev = som_fit(pts, 50).points
    mask2 = mask.copy()
    cv2.circle(mask2, (320, 280), 45, 0, -1)
    fit = som_fit(mask_points(mask2), 50, prev, occlusion=True, expected_half_width=4.0)
    assert fit.hidden is not None and 5 <= fit.hidden.sum() <= 12
    assert 0.75 < fit.support < 0.9
    assert point_to_polyline(fit.points, rod).max() < 2.0
    plain = som_fit(mask_points(mask2), 50, prev)  # occlusion off: nothing held, the gap still counted unseen
    assert plain.hidden is None and plain.support < 0.9


def test_bench_occlusion_runs_and_prints_a_table(capsys, tmp_path):
    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    out = tmp_path / "occ.json"
    assert bench.run(p.parse_args(["--frames", "1", "--hold-frames", "2", "--json", str(out)])) == 0
    text = capsys.readouterr().out
    assert "hidden" in text and "conf" in text and "20%" in text
    import json

    rows = json.loads(out.read_text())["rows"]
    assert rows["first@0.20"]["valid"] == 1.0 and rows["first@0.20"]["hold"] == 1.0
    assert rows["first@0.00"]["hold"] == 0.0 and rows["cold@0.20"]["hold"] == 1.0
