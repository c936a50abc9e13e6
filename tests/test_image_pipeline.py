import numpy as np
import pytest

from rodservo.bench.centerline import errors, make_frame, markers_for
from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.image_pipeline import CenterlineExtractor, ImagePipeline
from rodservo.drivers.base import Camera, Frame
from rodservo.sim.camera import PinholeCamera, SimCameraConfig, render_px, render_scene, true_centerline_px

STYLE = SimCameraConfig()


def _rod_from_angles(theta, length=500.0, start=(70.0, 240.0), n=400):
    t = np.linspace(0, 1, n)
    th = theta(t)
    ds = length / (n - 1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(th[:-1]), np.sin(th[:-1])], 1) * ds, axis=0)])
    return xy + np.asarray(start)


def _render(rod, occluders=None, markers=True):
    mk = markers_for(rod, 30.0) if markers else []
    return render_px(640, 480, STYLE, rod, mk, occluders=occluders)


def test_end_to_end_table_frame_conventions():
    """Rod in the table frame → render_scene → pipeline: first point at the right gripper."""
    cam = PinholeCamera(STYLE, 640, 480)
    s = np.linspace(0, 1, 200)
    x = -0.2 + 0.4 * s
    y = 0.05 + 0.12 * np.sin(np.pi * s)
    rod = np.stack([x, y], axis=1)
    scale = 0.5 / np.sum(np.linalg.norm(np.diff(rod, axis=0), axis=1))
    rod = (rod - rod[0]) * scale + rod[0]  # 0.5 m long
    d0, d1 = rod[1] - rod[0], rod[-2] - rod[-1]
    grippers = [[*rod[0], np.arctan2(d0[1], d0[0])], [*rod[-1], np.arctan2(d1[1], d1[0])]]
    img = render_scene(cam, STYLE, rod, grippers)
    res = ImagePipeline(PerceptionConfig(), 640, 480).extract(img)
    assert res.valid, res.reason
    truth = true_centerline_px(cam, rod, 50)
    assert np.hypot(*(res.points[0] - truth[0])) < 2.0
    assert np.hypot(*(res.points[-1] - truth[-1])) < 2.0
    mean, worst, end, oriented = errors(res.points, cam.project(rod), truth)
    assert oriented and mean < 1.0 and worst < 4.0
    assert res.markers[0, 0] > res.markers[1, 0]  # row 0 = right marker
    for k in ("markers", "segment", "opening", "som", "total"):
        assert k in res.timings


@pytest.mark.parametrize("kind,cond", [("straight", "clean"), ("bent", "noise"), ("s_shape", "blur_noise"),
                                       ("strong", "shadow"), ("random", "noise")])
def test_pipeline_accuracy_on_rendered_frames(kind, cond):
    img, rod, truth = make_frame(kind, cond, np.random.default_rng(7))
    pipe = ImagePipeline(PerceptionConfig(), 640, 480)
    res = pipe.extract(img)
    assert res.valid, res.reason
    mean, worst, end, oriented = errors(res.points, rod, truth)
    assert oriented and mean < 1.0 and worst < 4.0 and end < 2.0
    assert pipe.expected_length == pytest.approx(500.0, rel=0.02)  # learned at the first valid frame
    res2 = pipe.extract(img)  # warm
    assert res2.valid and res2.warm
    assert errors(res2.points, rod, truth)[2] < 2.0


def test_warm_sequence_tracks_a_moving_rod():
    pipe = CenterlineExtractor(PerceptionConfig(), 640, 480)
    for k in range(10):
        rod = _rod_from_angles(lambda t, k=k: 0.8 * np.sin(2 * np.pi * t) * (1 - 0.03 * k), start=(90.0 + k, 250.0))
        res = pipe.extract(_render(rod))
        assert res.valid, res.reason
        assert res.warm == (k > 0)
        assert errors(res.points, rod, rod[::-1][[0, -1]].repeat(25, axis=0))[0] < 1.0


def test_rod_absent_is_invalid():
    rod = np.array([[100.0, 240.0], [540.0, 240.0]])
    img = render_px(640, 480, STYLE, rod, markers_for(rod, 30.0))
    img_no_rod = render_px(640, 480, STYLE, np.array([[-50.0, -50.0], [-40.0, -50.0]]), markers_for(rod, 30.0))
    res = ImagePipeline(PerceptionConfig()).extract(img_no_rod)
    assert not res.valid and "no rod" in res.reason and res.points is None
    assert ImagePipeline(PerceptionConfig()).extract(img).valid


def test_markers_missing_is_invalid():
    rod = np.array([[100.0, 240.0], [540.0, 240.0]])
    res = ImagePipeline(PerceptionConfig()).extract(render_px(640, 480, STYLE, rod, []))
    assert not res.valid and "markers" in res.reason


def test_rod_cut_in_two_is_invalid():
    rod = _rod_from_angles(lambda t: 0.6 * (t - 0.5))
    mid = rod[200]
    img = _render(rod, occluders=[{"center": mid, "radius": 15}])
    res = ImagePipeline(PerceptionConfig()).extract(img)
    assert not res.valid and "pieces" in res.reason


def test_rod_crossing_itself_is_invalid():
    loop = _rod_from_angles(lambda t: 2 * np.pi * np.clip((t - 0.3) / 0.4, 0, 1), start=(120.0, 300.0))
    res = ImagePipeline(PerceptionConfig(expected_length_px=500.0)).extract(_render(loop))
    assert not res.valid and res.reason, res.reason


def test_rod_folded_back_on_itself_is_invalid():
    # a hairpin: out 250 px, a tight U turn, back over itself 6 px apart
    out = np.stack([np.linspace(150, 400, 100), np.full(100, 240.0)], 1)
    turn = np.stack([400 + 3 * np.sin(np.linspace(0, np.pi, 20)), 243 - 3 * np.cos(np.linspace(0, np.pi, 20))], 1)
    back = np.stack([np.linspace(400, 160, 100), np.full(100, 246.0)], 1)
    rod = np.concatenate([out, turn, back])
    img = render_px(640, 480, STYLE, rod, [[120.0, 240.0], [130.0, 246.0 + 40]])
    res = ImagePipeline(PerceptionConfig(expected_length_px=500.0)).extract(img)
    assert not res.valid and ("length" in res.reason or "width" in res.reason or "fold" in res.reason), res.reason


def test_jump_is_invalid_then_recovers():
    cfg = PerceptionConfig()
    cfg.validity.jump_reset_frames = 3
    pipe = ImagePipeline(cfg)
    rod = _rod_from_angles(lambda t: 0.5 * np.sin(2 * np.pi * t), start=(80.0, 200.0))
    assert pipe.extract(_render(rod)).valid
    moved = rod + np.array([10.0, 60.0])
    results = [pipe.extract(_render(moved)) for _ in range(4)]
    assert not results[0].valid and "jump" in results[0].reason
    assert results[-1].valid  # after jump_reset_frames invalid frames the new pose is accepted


def test_reset_and_draw():
    img, rod, truth = make_frame("bent", "clean", np.random.default_rng(1))
    pipe = ImagePipeline(PerceptionConfig())
    res = pipe.extract(img)
    pipe.reset()
    assert pipe.previous is None
    assert not pipe.extract(img).warm
    out = ImagePipeline.draw(img, res)
    assert out.shape == img.shape and not np.array_equal(out, img)
    pipe.reset(forget=True)
    assert pipe.expected_length is None


def test_hsv_rod_segmentation():
    cfg = PerceptionConfig(rod_segmentation="hsv")
    img, rod, truth = make_frame("s_shape", "clean", np.random.default_rng(2))
    res = ImagePipeline(cfg).extract(img)
    assert res.valid and errors(res.points, rod, truth)[0] < 1.0


class StillCamera(Camera):
    """A camera that shows the same image in every new frame."""

    def __init__(self, image):
        self.image = image

    def connect(self):
        self.k = 0

    def read_latest(self):
        self.k += 1
        return Frame(image=self.image, timestamp=0.0, index=self.k)

    def disconnect(self):
        pass


def test_snapshot_command_writes_annotated_frame(tmp_path):
    import argparse

    from rodservo.commands import snapshot

    img, rod, truth = make_frame("bent", "noise", np.random.default_rng(9))

    p = argparse.ArgumentParser()
    snapshot.add_arguments(p)
    out = tmp_path / "snap.png"
    args = p.parse_args(["--out", str(out), "--frames", "2"])
    assert snapshot.run(args, camera_factory=lambda cfg, clock: StillCamera(img)) == 0
    import cv2

    saved = cv2.imread(str(out))
    assert saved.shape == img.shape and not np.array_equal(saved, img)
