import numpy as np

from rodservo.sim.camera import (
    PinholeCamera,
    Shadow,
    SimCameraConfig,
    marker_points_xy,
    render_px,
    render_scene,
    true_centerline_px,
)


def test_projection_conventions():
    cam = PinholeCamera(SimCameraConfig(focal_px=1000.0, center=[0.0, 0.05]), 640, 480)
    uv = cam.project([[0.0, 0.05], [0.1, 0.05], [0.0, 0.15]])
    assert np.allclose(uv[0], [319.5, 239.5])  # optical axis → image centre
    assert np.allclose(uv[1] - uv[0], [100.0, 0.0])  # u grows with x, focal px per metre
    assert np.allclose(uv[2] - uv[0], [0.0, -100.0])  # v grows with -y


def test_projection_yaw_and_inverse():
    cam = PinholeCamera(SimCameraConfig(yaw=0.3, center=[0.1, -0.02], focal_px=800.0), 320, 240)
    xy = np.random.default_rng(0).uniform(-0.1, 0.1, (20, 2))
    assert np.allclose(cam.unproject(cam.project(xy)), xy)
    d = cam.project([[0.1 + 0.01, -0.02]]) - cam.project([[0.1, -0.02]])
    assert np.isclose(np.hypot(*d[0]), 8.0)
    assert np.isclose(np.arctan2(d[0, 1], d[0, 0]), 0.3)  # image angle = yaw - phi
    assert np.isclose(cam.project_angle(0.0), 0.3)


def test_markers_behind_grippers():
    g = [[-0.2, 0.0, 0.0], [0.2, 0.0, np.pi]]
    m = marker_points_xy(g, 0.03)
    assert np.allclose(m, [[-0.23, 0.0], [0.23, 0.0]])


def test_render_scene_draws_rod_and_markers():
    style = SimCameraConfig()
    cam = PinholeCamera(style, 640, 480)
    x = np.linspace(-0.2, 0.2, 50)
    rod = np.stack([x, 0.05 + 0.05 * np.sin(np.pi * (x + 0.2) / 0.4)], axis=1)
    img = render_scene(cam, style, rod, [[-0.2, 0.05, 0.9], [0.2, 0.05, np.pi - 0.9]])
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    mid = cam.project(rod[25:26])[0]
    assert img[int(round(mid[1])), int(round(mid[0]))].max() < 60  # dark rod
    assert tuple(img[5, 5]) == tuple(style.background)
    mk = cam.project(marker_points_xy([[-0.2, 0.05, 0.9], [0.2, 0.05, np.pi - 0.9]], style.marker_offset))
    for u, v in mk:
        b, g, r = img[int(round(v)), int(round(u))]
        assert r > 180 and b < 60 and g < 60
    # mask width = rod width (exact anti-aliasing): count dark pixels along a column near the middle
    col = img[:, int(round(mid[0])), :].max(axis=1) <= 120
    assert abs(col.sum() - style.rod_width_px) <= 1


def test_true_centerline_starts_at_right_gripper():
    cam = PinholeCamera(SimCameraConfig(), 640, 480)
    rod = np.stack([np.linspace(-0.2, 0.2, 30), np.full(30, 0.05)], axis=1)
    tc = true_centerline_px(cam, rod, 50)
    assert tc.shape == (50, 2)
    assert tc[0, 0] > tc[-1, 0]  # first point is the right gripper (larger x → larger u)
    assert np.allclose(np.diff(tc[:, 0]), -400.0 / 49)


def test_noise_blur_occluders_shadows():
    style = SimCameraConfig(noise_std=5.0, blur_px=1.0)
    rod = np.array([[100.0, 240.0], [540.0, 240.0]])
    rng = np.random.default_rng(1)
    img = render_px(640, 480, style, rod, [[70, 240], [570, 240]], rng=rng,
                    occluders=[{"center": (320, 240), "radius": 20}],
                    shadows=[Shadow(np.array([[0, 0], [200, 0], [200, 100], [0, 100]], float), 0.5, 2.0)])
    assert img[240, 320].min() > 100  # occluder hides the rod
    assert img[40:60, 40:60].mean() < 0.7 * 200  # shadowed
    assert img[400:420, 400:420].std() > 2  # noise
