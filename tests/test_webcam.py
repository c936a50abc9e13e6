"""The simulated webcam: each effect at its lowest layer (camera model, renderer, driver clock)."""
import dataclasses
import hashlib
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rodservo.clock import SimClock
from rodservo.config import config_from_mapping, load_config
from rodservo.drivers.camera_sim import PoseHistory, SimCamera, render_priority
from rodservo.errors import ConfigError
from rodservo.sim.camera import PinholeCamera, SimCameraConfig, render_scene, true_centerline_px
from rodservo.sim.webcam import (
    IDEAL,
    WEBCAM,
    NoiseBank,
    WebcamRenderer,
    add_sensor_noise,
    exposure_gain,
    gripper_parts,
    mjpg_roundtrip,
    psnr,
)
from rodservo.sim.world import SimWorld

ROOT = Path(__file__).resolve().parents[1]


def style(**kw) -> SimCameraConfig:
    """The ideal preset with only the given effects on."""
    return SimCameraConfig(**kw)


def straight_rod(y=0.05, x0=-0.2, x1=0.2, n=101):
    x = np.linspace(x0, x1, n)
    return np.stack([x, np.full(n, y)], axis=1)


def sim_cfg(**sim):
    """The default config with the ideal camera, then `sim`'s camera keys."""
    cfg = load_config(None)
    cfg.camera.sim.preset = "ideal"
    for k, v in sim.items():
        setattr(cfg.camera.sim, k, v)
    return cfg


class MovingPose:
    """A pose source on the clock: the stacked poses move at constant velocity `v` (3 per arm)."""

    def __init__(self, cfg, clock, v):
        self.r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        self.clock, self.v = clock, np.asarray(v, float)

    def at(self, t):
        return self.r0 + self.v * t

    def __call__(self):
        return self.at(self.clock.now())


def camera_on(cfg, v=(0.0,) * 6, render=True, clock=None):
    clock = clock or SimClock()
    src = MovingPose(cfg, clock, v)
    cam = SimCamera(cfg, SimWorld(cfg), src, clock, render=render)
    return cam, clock, src


# ----------------------------------------------------------------------------- config


def test_preset_resolution_and_overrides():
    assert SimCameraConfig().effects() == IDEAL
    assert SimCameraConfig(preset="webcam").effects() == WEBCAM
    fx = SimCameraConfig(preset="webcam", jpeg_quality=0, tilt=[0.0, 0.1]).effects()
    assert fx.jpeg_quality == 0 and fx.tilt == (0.0, 0.1) and fx.read_noise == WEBCAM.read_noise
    assert not IDEAL.image_effects and WEBCAM.image_effects


def test_focal_length_height_and_focal_px():
    assert SimCameraConfig().focal_px == 1000.0  # 715 px lens, 0.715 m: the models' scale, exactly
    assert SimCameraConfig(height=0.8).focal_px == pytest.approx(715.0 / 0.8)  # camera moved up
    c = config_from_mapping({"camera": {"sim": {"focal_length_px": 800.0, "height": 0.5}}})
    assert c.camera.sim.focal_px == pytest.approx(1600.0) and c.camera.sim.focal_length == pytest.approx(800.0)
    assert SimCameraConfig(focal_px=800.0).focal_length == pytest.approx(800.0 * 0.715)
    with pytest.raises(ConfigError, match="focal_px"):
        config_from_mapping({"camera": {"sim": {"focal_length_px": 800.0, "focal_px": 1000.0}}})
    with pytest.raises(ConfigError, match="distortion"):
        config_from_mapping({"camera": {"sim": {"distortion": [-0.9, 0.0]}}})
    with pytest.raises(ConfigError, match="jpeg_quality"):
        config_from_mapping({"camera": {"sim": {"jpeg_quality": 101}}})


# ----------------------------------------------------------------------------- lens


def test_distortion_project_undistort_round_trip_and_opencv():
    st = style(distortion=[-0.12, 0.03], yaw=0.2)
    cam = PinholeCamera(st, 640, 480)
    uv = np.random.default_rng(0).uniform([5, 5], [635, 475], (200, 2))
    xy = cam.unproject(uv)
    assert np.allclose(cam.project(xy), uv, atol=1e-7)
    # a known point: 0.1 m right of the axis lies at normalised radius r = 0.1 / height
    r = 0.1 / cam.camera_height
    u = cam.project([[0.1 + cam.center[0], cam.center[1]]])[0, 0]
    ideal = PinholeCamera(style(yaw=0.2), 640, 480)
    shift = (u - 319.5) - (ideal.project([[0.1, 0.05]])[0] - [319.5, 239.5])
    radial = (u - 319.5, cam.project([[0.1, 0.05]])[0, 1] - 239.5)
    assert np.hypot(*radial) == pytest.approx(cam.focal_length_px * r * (1 - 0.12 * r ** 2 + 0.03 * r ** 4))
    assert np.all(np.abs(shift) > 0.1)
    # OpenCV's own undistortPoints inverts the same model
    K = np.array([[cam.focal_length_px, 0, 319.5], [0, cam.focal_length_px, 239.5], [0, 0, 1]])
    und = cv2.undistortPoints(cam.project(xy).reshape(-1, 1, 2), K, np.array([-0.12, 0.03, 0, 0, 0]))[:, 0]
    assert np.allclose(und, cam.normalised(xy), atol=1e-6)
    # barrel distortion pulls the corners in
    assert np.hypot(*(cam.project(ideal.unproject([[0, 0]])) - [319.5, 239.5])[0]) < np.hypot(319.5, 239.5)


def test_projection_matches_opencv_with_tilt_and_distortion():
    st = style(tilt=[0.05, -0.03], distortion=[-0.05, 0.02], yaw=0.4, center=[0.02, 0.04])
    cam = PinholeCamera(st, 640, 480)
    pts = np.random.default_rng(1).uniform([-0.25, -0.15, -0.05], [0.25, 0.25, 0.15], (100, 3))
    rvec, _ = cv2.Rodrigues(cam.R.T)
    tvec = -cam.R.T @ cam.position
    K = np.array([[cam.focal_length_px, 0, 319.5], [0, cam.focal_length_px, 239.5], [0, 0, 1]])
    ref, _ = cv2.projectPoints(pts, rvec, tvec, K, np.array([-0.05, 0.02, 0, 0, 0]))
    assert np.allclose(cam.project(pts), ref[:, 0], atol=1e-6)
    assert np.allclose(cam.project(cam.center[None]), [[319.5, 239.5]])  # the axis still meets center
    assert np.allclose(cam.unproject(cam.project(pts[:, :2])), pts[:, :2], atol=1e-9)


def test_straight_down_general_model_equals_the_similarity():
    st = style(yaw=0.3, center=[0.1, -0.02], focal_px=800.0)
    cam = PinholeCamera(st, 320, 240)
    xy = np.random.default_rng(2).uniform(-0.1, 0.1, (50, 2))
    general = cam._pixels(cam.normalised(xy))
    assert np.allclose(general, cam.project(xy), atol=1e-9)


def test_tilt_makes_a_square_a_trapezoid_of_the_expected_size():
    th, a = 0.2, 0.1
    cam = PinholeCamera(style(tilt=[th, 0.0]), 640, 480)
    cx, cy = cam.center
    H, f = cam.camera_height, cam.focal_length_px
    sq = np.array([[cx - a / 2, cy + a / 2], [cx + a / 2, cy + a / 2], [cx + a / 2, cy - a / 2],
                   [cx - a / 2, cy - a / 2]])
    uv = cam.project(sq)
    top, bottom = uv[1, 0] - uv[0, 0], uv[2, 0] - uv[3, 0]
    def depth(dy):  # along the optical axis
        return (dy + H * np.tan(th)) * np.sin(th) + H * np.cos(th)

    assert top == pytest.approx(f * a / depth(a / 2), rel=1e-9)
    assert bottom == pytest.approx(f * a / depth(-a / 2), rel=1e-9)
    assert top < bottom  # the far (top) edge is smaller
    assert np.isclose(uv[0, 1], uv[1, 1]) and np.isclose(uv[2, 1], uv[3, 1])  # edges stay horizontal
    assert uv[0, 0] - 319.5 == pytest.approx(-(uv[1, 0] - 319.5))  # symmetric about the axis


def test_truth_goes_through_the_same_camera_model():
    cfg = sim_cfg(tilt=[0.03, 0.02], distortion=[-0.05, 0.02])
    cam, clock, src = camera_on(cfg, render=False)
    cam.connect()
    f = cam.read_latest()
    pts = SimWorld(cfg).rod_points(src.at(0.0))
    assert np.allclose(f.truth, true_centerline_px(cam.camera, pts, cfg.perception.n_points))
    ideal = true_centerline_px(PinholeCamera(SimCameraConfig()), pts, cfg.perception.n_points)
    assert np.abs(f.truth - ideal).max() > 1.0


# ----------------------------------------------------------------------------- clock


def test_frames_at_camera_fps_on_its_own_clock():
    cfg = sim_cfg(exposure_s=0.01, latency_s=0.02, phase_s=0.004, clock_error_ppm=1000.0)
    cfg.camera.fps = 25.0
    cam, clock, _ = camera_on(cfg, render=False, clock=SimClock(3.0))
    cam.connect()
    seen = {}
    while clock.now() < 5.0:
        f = cam.read_latest()
        if f is not None:
            seen.setdefault(f.index, (f.timestamp, clock.now()))
        clock.advance(0.001)
    ks = sorted(seen)
    assert ks == list(range(len(ks)))  # read every ms: no frame skipped
    period = 1.0 / (25.0 * (1 + 1000e-6))
    ts = np.array([seen[k][0] for k in ks])
    assert np.allclose(np.diff(ts), period, atol=1e-9)
    assert ts[0] == pytest.approx(3.0 + 0.004 + 0.005)  # t_0 = connect + phase, stamp mid-exposure
    assert len(ks) == int((2.0 - 0.004 - 0.03) / period) + 1


def test_latency_shows_in_frame_ages():
    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05)
    cam, clock, _ = camera_on(cfg, render=False)
    cam.connect()
    assert cam.read_latest() is None  # nothing delivered before exposure + latency
    clock.advance(0.0699)
    assert cam.read_latest() is None
    clock.advance(0.0002)
    f = cam.read_latest()
    assert f.index == 0 and clock.now() - f.timestamp == pytest.approx(0.06, abs=3e-4)  # exposure/2 + latency
    assert f.meta["delivered"] == pytest.approx(0.07) and f.meta["exposure"] == pytest.approx((0.0, 0.02))
    ages = []
    for k in range(300):  # the loop's 30 Hz reads at another phase
        clock.sleep_until(0.1234 + k / 30.0)
        f = cam.read_latest()
        ages.append(clock.now() - f.timestamp)
        assert cam.read_latest() is f  # the same frame until a newer one is delivered
    assert min(ages) >= 0.06 - 1e-9 and max(ages) < 0.06 + 1 / 30.0


def test_pose_history_interpolates_and_snaps():
    h = PoseHistory(keep_s=1.0)
    h.add(0.0, [0.0, 0.0, 0.0])
    h.add(0.1, [1.0, 2.0, 3.0])
    assert np.allclose(h.at(0.025), [0.25, 0.5, 0.75])
    assert np.array_equal(h.at(0.1 - 1e-12), [1.0, 2.0, 3.0]) and np.array_equal(h.at(-1.0), [0, 0, 0])
    for k in range(2, 40):
        h.add(0.1 * k, [k, 0, 0])
    assert h.t[0] >= 3.9 - 1.0 - 0.1 - 1e-9  # pruned to the kept window


def test_frames_render_the_poses_at_their_capture_time():
    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05)
    v = [0.01, -0.008, 0.05, -0.01, 0.005, -0.05]
    cam, clock, src = camera_on(cfg, v=v, render=False)
    cam.connect()
    for k in range(1, 40):
        clock.sleep_until(k / 30.0)
        f = cam.read_latest()
        if f is None:
            continue
        assert np.allclose(f.meta["pose"], src.at(f.timestamp), atol=1e-12)  # linear motion: exact
        ref = true_centerline_px(cam.camera, SimWorld(cfg).rod_points(src.at(f.timestamp)), 50)
        assert np.abs(f.truth - ref).max() < 1e-3
        assert np.abs(f.truth - true_centerline_px(cam.camera, SimWorld(cfg).rod_points(src()), 50)).max() > 0.05


# ----------------------------------------------------------------------------- image effects


def _table_only(st, **kw):
    cam = PinholeCamera(st, 640, 480)
    return WebcamRenderer(cam, st).render([straight_rod(y=5.0)], None, **kw)  # the rod far outside the view


def test_vignetting_and_light_gradient_change_brightness_as_set():
    img = _table_only(style(vignetting=0.3)).astype(float)
    assert img[0, 0].mean() == pytest.approx(0.7 * 200, abs=0.6)
    assert img[240, 320].mean() == pytest.approx(200, abs=0.6)
    assert img[0, 320].mean() == pytest.approx(200 * (1 - 0.3 * 239.5 ** 2 / (319.5 ** 2 + 239.5 ** 2)), abs=0.6)
    img = _table_only(style(light_gradient=0.4, light_gradient_angle=0.0)).astype(float)
    assert img[100, 0].mean() == pytest.approx(0.8 * 200, abs=0.6)
    assert img[300, 639].mean() == pytest.approx(1.2 * 200, abs=0.6)
    assert np.ptp(img[:, 320].mean(axis=1)) <= 1.0  # constant across the gradient


@pytest.mark.parametrize("level", [50, 200])
def test_noise_has_the_set_std_shot_grows_as_sqrt_signal(level):
    read, shot = 2.0, 0.1
    img = np.full((480, 640, 3), float(level), np.float32)
    bank = NoiseBank(img.size, 0)
    out = add_sensor_noise(img.copy(), read, shot, 0.0, bank.window(np.random.default_rng(1)))
    assert (out - level).std() == pytest.approx(np.sqrt(read ** 2 + shot * level), rel=0.02)
    # through the renderer (8 bits): a uniform table at `level`
    st = style(read_noise=read, shot_noise=shot, background=[level] * 3)
    frame = _table_only(st).astype(float)
    assert frame.std() == pytest.approx(np.sqrt(read ** 2 + shot * level + 1 / 12), rel=0.03)
    assert abs(frame.mean() - level) < 0.05


def test_noise_frames_differ_and_repeat_by_seed():
    st = style(read_noise=3.0)
    a, b = _table_only(st, frame_index=0), _table_only(st, frame_index=1)
    assert not np.array_equal(a, b) and np.array_equal(a, _table_only(st, frame_index=0))
    assert abs(np.corrcoef(a[..., 0].ravel().astype(float), b[..., 0].ravel().astype(float))[0, 1]) < 0.02


def test_mjpg_round_trip_through_opencv_at_the_set_quality():
    st = style(read_noise=2.0, shot_noise=0.05, rod_sheen=0.3)
    cam = PinholeCamera(st)
    rod = straight_rod()
    g = [[-0.2, 0.05, 0.0], [0.2, 0.05, np.pi]]
    raw = WebcamRenderer(cam, st).render([rod], [g], full_frame=True)
    out = {}
    for q in (30, 60, 80, 95):  # the whole frame through the codec (the default: the region where the rod is)
        out[q] = WebcamRenderer(cam, dataclasses.replace(st, jpeg_quality=q)).render([rod], [g], full_frame=True)
        ok, buf = cv2.imencode(".jpg", raw, [cv2.IMWRITE_JPEG_QUALITY, q, cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422])
        assert np.array_equal(out[q], cv2.imdecode(buf, cv2.IMREAD_COLOR))  # OpenCV's own codec
    p = {q: psnr(raw, im) for q, im in out.items()}
    assert p[30] < p[60] < p[80] < p[95]
    assert 36.0 < p[80] < 48.0 and p[30] > 30.0  # measured: q80 ≈ 41 dB on a noisy frame
    assert psnr(raw, mjpg_roundtrip(raw, 80)) == pytest.approx(p[80])


def test_motion_blur_widens_the_rod_along_its_motion():
    st = style()
    cam = PinholeCamera(st)
    rods = [straight_rod(y=0.05 + d) for d in np.linspace(0.0, 0.006, 13)]  # 6 px across the rod
    r = WebcamRenderer(cam, st)
    still = r.render([rods[6]], None)[:, 320].max(axis=1).astype(float)
    moving = r.render(rods, None)[:, 320].max(axis=1).astype(float)
    def dark(col):  # rod width in px from the coverage
        return np.sum((200.0 - col) / (200.0 - 40.0))

    assert dark(still) == pytest.approx(8.0, abs=0.1) and dark(moving) == pytest.approx(8.0, abs=0.1)
    assert np.sum(moving < 199) >= np.sum(still < 199) + 5  # spread over the 6 px of motion
    assert (moving < 45).sum() <= (still < 45).sum() - 4  # its fully dark core shrinks by the motion
    u = np.flatnonzero(np.abs(np.diff(r.render(rods, None)[240, :, 0].astype(int))) > 3)
    assert u.size == 0 or 100 < u.min()  # nothing smeared along the rod's own length


def test_motion_blur_in_the_driver_follows_the_exposure():
    v = [0.0, 0.0, 0.0, 0.0, 0.3, 0.0]  # the right gripper sweeps sideways at 0.3 m/s: 6 px in 20 ms
    widths = {}
    for blur in (False, True):
        cfg = sim_cfg(exposure_s=0.02, motion_blur=blur)
        cam, clock, _ = camera_on(cfg, v=v)
        cam.connect()
        clock.sleep_until(0.1)
        f = cam.read_latest()
        c = f.truth[5]  # near the right end, which moves most
        u = int(round(c[0]))
        widths[blur] = np.sum(f.image[int(c[1]) - 20:int(c[1]) + 20, u].max(axis=1) < 198)
    assert widths[True] >= widths[False] + 3


def test_shadow_falls_where_the_light_direction_says():
    az, el, h = 0.0, np.pi / 4, 0.05  # light from +x at 45°: shadows shift 5 cm toward −x on the table
    st = style(shadow_strength=0.5, shadow_softness_px=0.0, light_direction=[az, el], rod_height=h)
    cam = PinholeCamera(st)
    rod = np.stack([np.full(60, 0.0), np.linspace(-0.05, 0.15, 60)], axis=1)  # vertical in the image
    img = WebcamRenderer(cam, st).render([rod], None).astype(float)
    shadow_uv = cam.project(np.array([[-h, 0.05, -h]]))[0]  # (x − h cot el, y) on the table at z = −h
    u, v = int(round(shadow_uv[0])), int(round(shadow_uv[1]))
    assert img[v, u].mean() == pytest.approx(100.0, abs=3)
    assert img[v, u - 20].mean() == pytest.approx(200.0, abs=1) and img[v, u + 20].mean() == pytest.approx(200, abs=1)


def test_texture_exposure_drift_and_sheen():
    tex = _table_only(style(texture=0.05, texture_scale_px=1.5)).astype(float)
    assert tex.std() / tex.mean() == pytest.approx(0.05, rel=0.1)
    g = [exposure_gain(t, 0.04, 15.0, 0) for t in np.linspace(0, 60, 601)]
    assert max(g) <= 1.04 + 1e-12 and min(g) >= 0.96 - 1e-12 and np.ptp(g) > 0.05
    assert max(abs(np.diff(g))) < 0.004  # slow: under 0.4 % per 0.1 s
    st = style(exposure_drift=0.04)
    a, b = _table_only(st, t=0.0).mean(), _table_only(st, t=7.0).mean()
    assert a / b == pytest.approx(exposure_gain(0.0, 0.04, 15.0, 0) / exposure_gain(7.0, 0.04, 15.0, 0), abs=3e-3)
    cam = PinholeCamera(style())
    plain = WebcamRenderer(cam, style(light_gradient=1e-9)).render([straight_rod()], None)
    shiny = WebcamRenderer(cam, style(rod_sheen=0.5, light_direction=[np.pi / 2, 1.0])).render([straight_rod()], None)
    col_p, col_s = plain[:, 320, 0].astype(int), shiny[:, 320, 0].astype(int)
    assert col_s.max() == 200 and col_p[230:250].min() == 40
    rod_rows = np.flatnonzero(col_p < 120)
    assert col_s[rod_rows].max() > 40 + 0.3 * (255 - 40)  # a highlight of about sheen × (255 − rod)
    assert np.argmax(col_s[rod_rows]) < len(rod_rows) / 2  # on the light's side (+y: the image's top)


def test_grippers_and_arms_are_drawn_at_the_rods_ends():
    st = style(grippers=True)
    cam = PinholeCamera(st)
    g = [[-0.2, 0.05, 0.0], [0.2, 0.05, np.pi]]
    img = WebcamRenderer(cam, st).render([straight_rod()], [g])
    for pose in g:
        parts = gripper_parts(pose)
        hx = parts["housing"][0].mean(axis=0)
        u, v = cam.project(np.array([[hx[0], hx[1] + 0.02, 0.03]]))[0]
        assert tuple(img[int(round(v)), int(round(u))]) == tuple(st.gripper_color)
        ax = parts["arm"][0].mean(axis=0)
        u, v = cam.project(np.array([[*ax, 0.12]]))[0]
        if 0 <= u < 640:
            assert tuple(img[int(round(v)), int(round(u))]) == tuple(st.arm_color)
        m = cam.project(np.array([[pose[0] - 0.03 * np.cos(pose[2]), pose[1], 0.03]]))[0]
        b, gg, r = img[int(round(m[1])), int(round(m[0]))]
        assert r > 180 and b < 60  # the marker on the housing's top
    # without the grippers the same places show the table
    plain = render_scene(cam, style(), straight_rod(), g)
    assert (plain == 200).all(axis=2).mean() > (img == 200).all(axis=2).mean() + 0.03


# ----------------------------------------------------------------------------- the whole camera


def _webcam_frames(seed, n=6):
    cfg = sim_cfg(preset="webcam", seed=seed)
    cam, clock, _ = camera_on(cfg, v=[0.01, 0.005, 0.05, -0.01, 0.0, -0.05])
    cam.connect()
    out = []
    for k in range(1, 40):
        clock.sleep_until(k / 30.0)
        f = cam.read_latest()
        if f is not None and (not out or out[-1].index != f.index):
            out.append(f)
        if len(out) == n:
            return out
    return out


def test_only_the_changed_blocks_are_coded_and_decode_as_in_the_whole_frame():
    """The webcam renderer lights, noises and codes only the JPEG MCUs (16x8 px at 4:2:2) that
    differ from the bare table, with their side neighbours: without noise, a frame equals the
    whole frame put through the light and the codec, but in the first and last column of some
    MCUs (the codec's horizontal chroma upsampling sees the background beside them), by at most
    2 grey levels; the MCUs where nothing is drawn are the cached background frame's."""
    cfg = load_config(None)
    cfg.camera.sim.preset = "webcam"
    quiet = dataclasses.replace(cfg.camera.sim, read_noise=0.0, shot_noise=0.0, exposure_drift=0.0)
    world = SimWorld(cfg)
    r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    pts, g = world.rod_points(r0), world.marker_grippers(r0)
    cam = PinholeCamera(quiet, 640, 480)
    r = WebcamRenderer(cam, quiet)
    assert r.block == (16, 8)
    tiled, whole = r.render([pts], [g]), r.render([pts], [g], full_frame=True)
    d = np.abs(tiled.astype(int) - whole).max(axis=2)
    assert 0 < d.max() <= 2
    side = (np.arange(640) % 16 == 0) | (np.arange(640) % 16 == 15)
    assert d[:, ~side].max() == 0 and (d > 0).sum() < 500
    noisy = WebcamRenderer(PinholeCamera(cfg.camera.sim, 640, 480), dataclasses.replace(cfg.camera.sim,
                                                                                         exposure_drift=0.0))
    f = noisy.render([pts], [g], frame_index=5)
    assert np.array_equal(f[:64], noisy.background(5)[:64])  # nothing drawn in the top band: the background's
    assert not np.array_equal(f, noisy.background(5))


def test_same_seed_same_frames_other_seed_other_frames():
    a, b, c = _webcam_frames(3), _webcam_frames(3), _webcam_frames(4)
    assert len(a) == 6
    for fa, fb, fc in zip(a, b, c, strict=False):
        assert fa.index == fb.index and fa.timestamp == fb.timestamp
        assert np.array_equal(fa.image, fb.image) and np.array_equal(fa.truth, fb.truth)
        assert not np.array_equal(fa.image, fc.image)
        assert np.array_equal(fa.truth, fc.truth)  # the seed is the picture's, not the scene's


def _sha(*arrays):
    h = hashlib.sha1()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_ideal_preset_is_todays_renderer_bit_for_bit():
    """Hashes of frames rendered by the renderer before the webcam existed (commit 852c358)."""
    x = np.linspace(-0.2, 0.2, 101)
    rod = np.stack([x, 0.05 + 0.05 * np.sin(np.pi * (x + 0.2) / 0.4)], 1)
    g = [[-0.2, 0.05, 0.9], [0.2, 0.05, np.pi - 0.9]]
    before = {0: ("0465740f8e2a9298deb473219aaf1cecfcc5a2ba", "1d30f9618c226f31e0f6ea3e6a7283ea8634b5a4"),
              1: ("5c9039c6aa8a2f98c3b9fc5c546dfe04520ed805", "1d30f9618c226f31e0f6ea3e6a7283ea8634b5a4"),
              2: ("593dd87232a2bf47a3cbd9346fe3455ba5e1bc71", "bc4b153c4f809b7bd931a07b16ec7f3a754a81e0")}
    styles = [SimCameraConfig(), SimCameraConfig(noise_std=3.0),
              SimCameraConfig(yaw=0.3, focal_px=800.0, blur_px=1.0, center=[0.01, 0.04])]
    for i, st in enumerate(styles):
        cam = PinholeCamera(st, 640, 480)
        assert _sha(render_scene(cam, st, rod, g, rng=np.random.default_rng(5))) == before[i][0]
        assert _sha(true_centerline_px(cam, rod, 50)) == before[i][1]


def test_ideal_preset_driver_frames_bit_for_bit():
    """The sim camera driver beside the sim arms, read at the loop's 30 Hz (hash from commit 852c358)."""
    from rodservo.drivers.registry import build_rig

    cfg = load_config(None)
    cfg.perception.source = "image"
    cfg.camera.sim.preset = "ideal"
    cfg.camera.sim.noise_std = 2.0
    clock = SimClock()
    rig = build_rig(cfg, clock)
    rig.robot.connect()
    rig.camera.connect()
    h = hashlib.sha256()
    for k in range(12):
        rig.robot.read()
        f = rig.camera.read_latest()
        assert f.index == k and f.timestamp == pytest.approx(k / 30.0) and clock.now() - f.timestamp < 1e-12
        h.update(f.image.tobytes())
        h.update(np.round(f.truth, 9).tobytes())
        rig.robot.send(np.array([0.01, -0.01, 0.05, -0.005, 0.01, -0.1]))
        clock.sleep_until((k + 1) / 30.0)
    assert h.hexdigest() == "037e8b8aecd5681901376d8a53f30147202550f930890db76bb14e1c569fecd0"


def test_webcam_frame_in_budget_shape_and_plausible():
    frames = _webcam_frames(0, n=2)
    img = frames[-1].image
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    c = frames[-1].truth[25]
    assert img[int(round(c[1])), int(round(c[0]))].max() < 120  # the rod is still dark where the truth says


@pytest.mark.parametrize("render_in", ["process", "thread"])
def test_runs_on_the_real_clock(render_in):
    """A real clock: a process (or a thread) of the camera's own renders the frames as they fall due;
    the loop's reads (30 Hz) only take the newest delivered one: the same frame ages and newest-frame
    behaviour as on a simulated clock, and the read costs next to nothing."""
    import time

    from rodservo.clock import RealClock

    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05, render_in=render_in)
    cfg.camera.sim.preset = "webcam"
    clock = RealClock()
    cam, _, _ = camera_on(cfg, render=True, clock=clock)
    assert cam.threaded and cam.render_in == render_in
    cam.connect()
    try:
        assert cam.read_latest() is None
        t0, frames, reads = clock.now(), [], []
        for k in range(1, 31):  # one second of the loop's reads
            clock.sleep_until(t0 + k / 30.0)
            w = time.perf_counter()
            f = cam.read_latest()
            reads.append(time.perf_counter() - w)
            if f is not None:
                frames.append((clock.now(), f))
                assert f.meta["delivered"] <= clock.now() + 1e-6  # never before its delivery time
                assert cam.read_latest() is f or cam.read_latest().index > f.index  # the newest, the same object
        assert len(frames) >= 10  # (30 on an idle machine; a loaded one renders some late: the older frame meanwhile)
        ages = [now - f.timestamp for now, f in frames]
        assert min(ages) >= 0.06 - 1e-6  # exposure/2 + latency at least
        idx = [f.index for _, f in frames]
        assert idx == sorted(idx) and len(set(idx)) >= 8
        assert len(cam.render_s) >= 1 and len(cam.render_s) + cam.loop_rendered >= 8  # (the read renders a late one)
        assert frames[-1][1].image.shape == (480, 640, 3)
        assert renderer_alive(cam)
        truth = frames[-1][1].truth
        img = frames[-1][1].image
        assert img[int(round(truth[25][1])), int(round(truth[25][0]))].max() < 120  # the rod where the truth says
    finally:
        cam.disconnect()
    assert not renderer_alive(cam)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_the_rendering_thread_runs_at_a_lower_priority_than_the_loop():
    """Linux: the camera's rendering thread sets its own nice value below the loop thread's
    (`render_priority`), as the OS reports it for that thread; the loop's thread keeps its own."""
    import os
    import threading
    import time

    from rodservo.clock import RealClock

    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05, render_in="thread")
    cfg.camera.sim.preset = "webcam"
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    cam, clock, _ = camera_on(cfg, render=True, clock=RealClock())
    assert cam.render_nice == 10
    cam.connect()
    try:
        tid = cam._thread.native_id
        end = time.monotonic() + 5.0
        while cam.render_thread_nice is None and time.monotonic() < end:
            cam.read_latest()
            time.sleep(0.01)
        want = render_priority(mine, cam.render_nice)
        assert want > mine or mine == 19
        assert cam.render_thread_nice == want
        assert os.getpriority(os.PRIO_PROCESS, tid) == want  # the OS's own figure for that thread
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine
    finally:
        cam.disconnect()


def test_render_priority_yields_to_the_loop_not_to_other_programs():
    assert render_priority(-10, 10) == 0  # the loop at loop.nice -10: the thread at the default priority
    assert render_priority(0, 10) == 1 and render_priority(5, 10) == 6  # never below the others unless the loop is
    assert render_priority(-20, 10) == -10 and render_priority(-3, 2) == -1
    assert render_priority(18, 10) == 19 and render_priority(19, 10) == 19
    assert render_priority(-10, 0) == -10  # render_nice 0: the loop's own


def thread_alive(cam) -> bool:
    import threading

    return any(t.name == f"rodservo-sim-camera-{id(cam):x}" and t.is_alive() for t in threading.enumerate())  # its own


def pid_alive(pid) -> bool:
    """Process `pid` exists and is not a zombie (Linux /proc)."""
    import os

    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, TypeError):
        return False if pid is None else os.path.exists(f"/proc/{pid}")


def renderer_alive(cam) -> bool:
    return thread_alive(cam) if cam.render_in == "thread" else pid_alive(cam.render_pid)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values and affinity are Linux's")
def test_the_rendering_process_runs_below_the_loop_on_a_cpu_of_its_own():
    """The rendering process (the default on a real clock) takes `render_priority` of the loop
    thread's nice value, as the OS reports it for that process, and is kept on one CPU, the last the
    loop's process may use (rodservo.cpus.pin_to_background); the loop's thread keeps both its own."""
    import os
    import threading

    from rodservo.clock import RealClock

    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05)
    cfg.camera.sim.preset = "webcam"
    assert cfg.camera.sim.render_in == "process"
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    cpus = os.sched_getaffinity(0)
    cam, clock, _ = camera_on(cfg, render=True, clock=RealClock())
    cam.connect()
    try:
        pid = cam.render_pid
        assert pid != os.getpid() and pid_alive(pid)
        from rodservo.drivers.camera_sim_process import H_LOOP_DONE

        assert cam._proc.b.header[H_LOOP_DONE] == -1  # frame 0 is the renderer's to render (not "done by the loop")
        want = render_priority(mine, cam.render_nice)
        assert cam.render_thread_nice == want == os.getpriority(os.PRIO_PROCESS, pid)
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine
        if len(cpus) >= 2:
            assert os.sched_getaffinity(pid) == {max(cpus)}
        assert os.sched_getaffinity(0) == cpus
    finally:
        cam.disconnect()
    assert not pid_alive(pid)


def test_a_rendering_process_that_dies_is_a_lost_camera_at_the_next_due_read():
    """SIGKILL the rendering process: once a frame falls due that it did not deliver (and the newest
    is too old to stand in), the read raises DriverError (source camera) naming it, which the loop
    treats as a lost camera; it never waits on the dead process."""
    import os
    import signal
    import time

    from rodservo.clock import RealClock
    from rodservo.errors import DriverError

    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05)
    cfg.camera.sim.preset = "webcam"
    cam, clock, _ = camera_on(cfg, render=True, clock=RealClock())
    cam.connect()
    try:
        end = time.monotonic() + 10.0
        while cam.read_latest() is None and time.monotonic() < end:
            time.sleep(1 / 30.0)
        os.kill(cam.render_pid, signal.SIGKILL)
        worst, t_kill = 0.0, time.monotonic()
        with pytest.raises(DriverError, match="rendering process died") as err:
            while time.monotonic() - t_kill < 5.0:
                w = time.monotonic()
                cam.read_latest()
                worst = max(worst, time.monotonic() - w)
                time.sleep(1 / 30.0)
        assert err.value.source == "camera"
        assert time.monotonic() - t_kill <= cfg.camera.max_frame_age_s + 1.0
        assert worst < 0.5  # a read never waits on the dead process
    finally:
        cam.disconnect()


def test_the_rendering_process_leaves_by_itself_when_its_parent_dies(tmp_path):
    """A parent killed (SIGKILL: no clean-up) leaves no renderer behind: it notices within its
    bound (parent pid checked at least every 0.25 s) and exits."""
    import subprocess
    import time

    script = tmp_path / "parent.py"
    script.write_text(
        "import sys, time\n"
        f"sys.path.insert(0, {str(ROOT / 'src')!r})\n"
        "from rodservo.config import load_config\n"
        "from rodservo.clock import RealClock\n"
        "from rodservo.drivers.camera_sim import SimCamera\n"
        "from rodservo.sim.world import SimWorld\n"
        "import numpy as np\n"
        "cfg = load_config(None)\n"
        "r = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)\n"
        "cam = SimCamera(cfg, SimWorld(cfg), lambda: r, RealClock(), render=True)\n"
        "cam.connect()\n"
        "print(cam.render_pid, flush=True)\n"
        "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(parent.stdout.readline())
        assert pid_alive(pid)
        parent.kill()
        parent.wait(5)
        end = time.monotonic() + 5.0
        while pid_alive(pid) and time.monotonic() < end:
            time.sleep(0.02)
        assert not pid_alive(pid), "the rendering process outlived its parent"
    finally:
        parent.kill()


@pytest.mark.parametrize("render_in", ["process", "thread"])
def test_the_renderer_reports_an_unreachable_rod_at_the_next_read(render_in):
    import time

    from rodservo.clock import RealClock
    from rodservo.errors import DriverError

    cfg = sim_cfg(exposure_s=0.02, latency_s=0.05, render_in=render_in)
    clock = RealClock()
    far = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    far[0] -= 2.0  # the grippers 2 m further apart than the rod is long
    cam = SimCamera(cfg, SimWorld(cfg), lambda: far, clock, render=True)
    cam.connect()
    try:
        with pytest.raises(DriverError, match="sim camera"):
            for _ in range(60):
                cam.read_latest()
                time.sleep(1 / 30.0)
    finally:
        cam.disconnect()


def test_a_simulated_clock_renders_lazily_on_the_loops_thread():
    cfg = sim_cfg()
    cam, clock, _ = camera_on(cfg, render=True)
    assert not cam.threaded
    cam.connect()
    clock.advance(0.05)
    assert cam.read_latest() is not None and not thread_alive(cam) and len(cam.render_s) == 0
