"""Segmentation that holds under uneven light and a verdict that is never confidently wrong
(issue 13, item 3): background-normalised rod mask, markers relative to the scene, mask-vs-
chain checks, hard frames, `snapshot --tune` on three rod/table colours."""
import argparse
import dataclasses

import cv2
import numpy as np
import pytest
from test_image_pipeline import StillCamera

from rodservo.bench import segmentation as bs
from rodservo.bench.centerline import errors, markers_for
from rodservo.config.fields import from_mapping
from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception import segmentation as sg
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.controller.perception.tuning import TuneError, tune, yaml_text
from rodservo.errors import ConfigError
from rodservo.sim.camera import Shadow, SimCameraConfig, render_px

CFG = PerceptionConfig(source="image")


def _rod(seed=0):
    return bs.right_last(bs._random_rod(np.random.default_rng(seed), 500.0))


# ------------------------------------------------------------------ the pieces


def test_background_keeps_shadow_edges_and_removes_the_rod():
    img = np.full((120, 200), 200, np.uint8)
    img[:, 100:] = 60  # a hard shadow edge
    img[55:63, 20:180] = np.where(np.arange(20, 180) < 100, 40, 12)[None, :]  # a rod 8 px wide crossing it
    bg = sg.table_background(img, 17, dark_rod=True)
    assert np.abs(bg[:, :98].astype(int) - 200).max() <= 1 and np.abs(bg[:, 102:].astype(int) - 60).max() <= 1
    mask, _, t = sg.normalised_mask(img, 0.2, 17)
    assert t == pytest.approx(0.6)
    rod = np.zeros_like(mask)
    rod[55:63, 20:180] = 255
    assert cv2.countNonZero(cv2.absdiff(mask, rod)) < 0.05 * 8 * 160  # the rod, in and out of the shadow (its
    # smoothed ends aside), nothing else


def test_mask_does_not_depend_on_the_light():
    rod = _rod(1)
    img = render_px(640, 480, SimCameraConfig(), rod, markers_for(rod, 30.0))
    base, _, _ = sg.normalised_mask(sg.channel_image(img, "gray"), 0.2, 17)
    for gain in (0.5, bs.gradient_gain((640, 480), 0.5, 0.7)):
        m, _, _ = sg.normalised_mask(sg.channel_image(bs.apply_gain(img, gain), "gray"), 0.2, 17)
        assert cv2.countNonZero(cv2.absdiff(m, base)) < 0.03 * cv2.countNonZero(base)


def test_a_light_rod_uses_the_opening():
    img = np.full((80, 160), 50, np.uint8)
    img[36:44, 10:150] = 200
    mask, _, _ = sg.normalised_mask(img, 4.0, 17)
    assert mask[40, 80] == 255 and mask[20, 80] == 0 and cv2.countNonZero(mask) == pytest.approx(8 * 140, rel=0.1)


def test_markers_are_found_in_a_shadow_and_noise_or_a_red_stripe_are_not_markers():
    rod = _rod(2)
    mk = markers_for(rod, 30.0)
    rng = np.random.default_rng(0)
    shadow = Shadow(bs._half_plane_quad(mk[0] + (40, 0), (-1.0, 0.0)), factor=0.3, blur_px=0.0)
    img = bs.add_noise(render_px(640, 480, SimCameraConfig(), rod, mk, shadows=[shadow]), 4.0, rng)
    found = ImagePipeline(CFG).find_markers(img)
    assert len(found) == 2 and min(np.linalg.norm(found - mk[::-1], axis=1).max(),
                                   np.linalg.norm(found - mk, axis=1).max()) < 2.0
    stripe = np.full((480, 640, 3), 200, np.uint8)
    stripe[200:210, 100:500] = (30, 30, 220)  # a red cable, not a disc
    assert len(ImagePipeline(CFG).find_markers(stripe)) == 0
    dark = bs.add_noise(np.full((480, 640, 3), 12, np.uint8), 6.0, rng)  # hue and saturation are noise
    assert len(ImagePipeline(CFG).find_markers(dark)) == 0


def test_rod_contrast_one_is_refused_with_one_line():
    with pytest.raises(ConfigError, match="rod_contrast"):
        from_mapping(PerceptionConfig, {"rod_contrast": 1.0}, source="test")


# ------------------------------------------------------------------ under light that varies


@pytest.mark.parametrize("cond", ["gradient", "shadow_hard", "shadow_soft", "shadow_marker", "dim", "mjpg"])
def test_centerline_holds_under_gradients_shadows_dimming_and_mjpg(cond):
    """The issue's targets: gradient 50 %, shadows 0.3× (hard, soft, over a marker), room at 0.5×:
    valid and within 1 px, warm-started and cold."""
    r = bs.run_condition("normalised", cond, sequences=2, frames=6, seed=3)
    for mode in ("warm", "cold"):
        assert r[mode]["valid"] == 1.0, (mode, r["reasons"])
        assert r[mode]["mean_px"] <= 1.0 and r[mode]["wrong"] == 0


def test_the_shadow_that_the_dark_threshold_took_for_the_rod():
    """A shadow at 0.55x / 0.45x over the lower half: the fixed dark threshold takes the shadowed
    table for the rod (the old verdict called such a frame valid, 152 px off); now it is invalid,
    and the default segmentation sees the rod. At 0.3x the default still does."""
    rod = _rod(4)
    half = Shadow(np.array([[-10.0, 240.0], [650.0, 240.0], [650.0, 490.0], [-10.0, 490.0]]), blur_px=3.0)
    truth = bs.resample_polyline(rod[::-1], 50)
    for f in (0.55, 0.45, 0.3):
        img = render_px(640, 480, SimCameraConfig(noise_std=2.0), rod, markers_for(rod, 30.0),
                        shadows=[dataclasses.replace(half, factor=f)])
        if f > 0.4:
            old = ImagePipeline(dataclasses.replace(CFG, rod_segmentation="dark")).extract(img)
            assert not old.valid and ("wide" in old.reason or "away from the chain" in old.reason), old.reason
        res = ImagePipeline(CFG).extract(img)
        assert res.valid, res.reason
        assert errors(res.points, rod, truth)[0] < 1.0


# ------------------------------------------------------------------ never confidently wrong


def test_hard_frames_are_never_judged_valid_and_wrong():
    """Random rods × light, plus frames where no correct centerline can be seen (shadow swallowing
    the rod, rod partly off the image, wrong rod colour, a dark object over it, no rod): cold
    and after a clean frame of the same rod, no frame is judged valid with a mean error above
    3 px (or reversed, or an end > 10 px off)."""
    out = bs.run_hard(40, seed=5)
    assert out["wrong"] == [], out["wrong"]
    kinds = out["kinds"]
    assert {"light", "swallowed", "off_image", "wrong_colour", "dark_blob", "no_rod"} <= set(kinds)
    assert kinds["light"]["valid"] >= 0.85 * kinds["light"]["n"]  # (most light-only frames are seen)
    assert kinds["no_rod"]["valid"] == 0 and kinds["off_image"]["valid"] == 0


def test_a_blob_attached_to_the_rod_is_invalid_on_the_first_frame():
    """Nothing learned yet: the chain's own local width catches a dark patch beside the rod,
    whether it is smaller than the closing (then it is in the mask) or, with the fixed dark
    threshold, larger."""
    rod = _rod(0)
    i = len(rod) // 2
    t = rod[i + 3] - rod[i - 3]
    n = np.array([-t[1], t[0]]) / np.hypot(*t)
    for radius, mode in ((10.0, "normalised"), (30.0, "dark")):
        img = render_px(640, 480, SimCameraConfig(), rod, markers_for(rod, 30.0),
                        occluders=[{"center": rod[i] + (radius + 2.0) * n, "radius": radius, "color": (40, 40, 40)}])
        res = ImagePipeline(dataclasses.replace(CFG, rod_segmentation=mode)).extract(img)
        assert not res.valid and "width" in res.reason, (mode, res.reason)


def test_a_rod_running_off_the_image_is_invalid():
    rng = np.random.default_rng(9)
    for _ in range(6):
        h = bs.hard_frame(rng, "off_image")
        res = ImagePipeline(CFG).extract(h["image"])
        assert not res.valid, h["text"]


# ------------------------------------------------------------------ snapshot --tune


STYLES = {
    "dark rod, light table": SimCameraConfig(),
    "light rod, dark table": SimCameraConfig(rod_color=[215, 215, 215], background=[70, 70, 70]),
    "blue rod, grey table": SimCameraConfig(rod_color=[200, 110, 40], background=[185, 185, 185]),
    "green rod, wooden table": SimCameraConfig(rod_color=[60, 160, 50], background=[110, 160, 200]),
}


@pytest.mark.parametrize("name", list(STYLES))
def test_tuned_settings_reach_the_same_validity_and_accuracy(name):
    style = STYLES[name]
    img, rod, truth = bs.sequence_frames("clean", 1, np.random.default_rng(3), style=style)[0]
    tr = tune(img)
    assert tr.result.valid
    assert tr.settings["expected_width_px"] == pytest.approx(8.0, abs=1.0)
    assert tr.settings["expected_length_px"] == pytest.approx(500.0, rel=0.03)
    cfg = from_mapping(PerceptionConfig, {**tr.settings, "source": "image"}, source="tuned")  # pastes as printed
    assert yaml_text(tr.settings).startswith("perception:\n  marker_hsv_low: [")
    for cond in ("gradient", "shadow_hard", "shadow_marker", "dim"):
        seq = bs.sequence_frames(cond, 4, np.random.default_rng([5, bs.CONDITIONS.index(cond)]), style=style)
        warm = ImagePipeline(cfg)
        for img, rod, truth in seq:
            for res in (warm.extract(img), ImagePipeline(cfg).extract(img)):
                j = bs.judge(res, rod, truth)
                assert j["valid"], (cond, res.reason)
                assert j["mean_px"] < 1.0


def test_tune_without_markers_says_so():
    rod = _rod(8)
    img = render_px(640, 480, SimCameraConfig(), rod, [])
    with pytest.raises(TuneError, match="markers"):
        tune(img)


def test_snapshot_tune_prints_yaml_and_writes_the_annotated_frame(tmp_path, capsys):
    from rodservo.commands import snapshot

    style = STYLES["blue rod, grey table"]
    img = bs.sequence_frames("clean", 1, np.random.default_rng(3), style=style)[0][0]

    p = argparse.ArgumentParser()
    snapshot.add_arguments(p)
    out = tmp_path / "tune.png"
    assert snapshot.run(p.parse_args(["--out", str(out), "--tune"]), camera_factory=lambda c, k: StillCamera(img)) == 0
    text = capsys.readouterr().out
    assert "rod_channel: min" in text or "rod_channel: red" in text
    assert "\nperception:\n" in text and "expected_width_px:" in text
    saved = cv2.imread(str(out))
    assert saved.shape == img.shape and not np.array_equal(saved, img)


def test_bench_segmentation_runs_and_prints_a_table(capsys, tmp_path):
    from rodservo.bench import segmentation as bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--sequences", "1", "--frames", "3", "--conditions", "clean,dim", "--methods", "all",
                         "--hard", "4", "--json", str(tmp_path / "s.json")])
    assert bench.run(args) == 0
    out = capsys.readouterr().out
    assert "colour_model" in out and "dim" in out and "hard frames" in out
    with pytest.raises(ConfigError, match="--conditions"):
        bench.run(p.parse_args(["--conditions", "fog"]))


def test_a_marker_on_a_gripper_housing_does_not_make_the_housing_look_like_rod():
    """The simulated webcam's grippers: each red marker sits on a dark housing. A bright marker
    once lifted the table-brightness estimate around it, so a ring of housing passed for rod and
    the mask came out 'in 2 pieces' (invalid frames; a run stopped). With the marker's disc
    painted from its surroundings the housing is no rod, in a ROI wide enough to hold both
    housings (as a warm start's is)."""
    from rodservo.clock import SimClock
    from rodservo.config.schema import Config
    from rodservo.drivers.camera_sim import SimCamera
    from rodservo.sim.sampling import rod_at_pose
    from rodservo.sim.world import SimWorld

    cfg = Config()
    cfg.camera.sim.preset = "ideal"
    cfg.camera.sim.grippers = True
    pose = np.array([0.332, -0.0176, 0.110, 0.332, -0.0005, 0.177])  # a pose where it happened
    world = SimWorld(cfg)
    rod_at_pose(cfg, pose, world)
    clock = SimClock()
    cam = SimCamera(cfg, world, lambda: pose, clock, render=True)
    cam.connect()
    clock.advance(0.1)
    frame = cam.read_latest()
    pipe = ImagePipeline(cfg.perception, cfg.camera.width, cfg.camera.height)
    res = pipe.extract(frame.image)
    assert res.valid, res.reason
    (ru, rv), (lu, lv) = res.markers
    roi = (int(max(lu - 40, 0)), int(max(min(lv, rv) - 170, 0)), int(min(ru + 40, 640)),
           int(min(max(lv, rv) + 150, 480)))
    raw = pipe.segment(frame.image, roi, res.markers)
    mask, pieces = pipe.clean(raw)
    assert pieces == 1
    rod = cv2.countNonZero(mask)
    assert cv2.countNonZero(raw) - rod < 0.06 * rod  # little but the rod passes the threshold (the opening takes it)
    assert np.mean(np.linalg.norm(np.asarray(res.points) - np.asarray(frame.truth), axis=1)) < 1.0
