"""Camera model: OpenCV projection agrees with Mitsuba's sensor rays; constructors; JSON."""
import numpy as np
import pytest

from mitsuface.camera import Camera


def _mitsuba_hit_pixel(cam: Camera, pixels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Shoot Mitsuba sensor rays through OpenCV pixels (film position (u + 0.5, v + 0.5) / (W, H))
    and return where each ray crosses the plane through its point, normal to the optical axis."""
    from meshes_for_tests import quad
    from mitsuface.backend import mitsuba
    from mitsuface.scene import build_head_scene

    mi = mitsuba()
    # the geometry is irrelevant for sample_ray: use the head scene's sensor
    scene = build_head_scene(quad(), np.ones((2, 2, 3), np.float32), cam, "ambient", spp=1)
    sensor = scene.sensors()[0]
    film = (pixels + 0.5) / np.array([cam.width, cam.height])  # Mitsuba film position in [0, 1]²
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(film.T.astype(np.float32)), mi.Point2f(0.5, 0.5))
    o = np.array(ray.o, np.float64).T
    d = np.array(ray.d, np.float64).T
    # intersect with the plane n·x = n·p, n = optical axis (camera z in world)
    n = cam.R[2]
    s = ((points - o) @ n) / (d @ n)
    return o + s[:, None] * d


@pytest.mark.parametrize("cx_off,cy_off", [(0.0, 0.0), (7.3, -4.1)])
def test_project_matches_mitsuba_sensor_rays(cx_off, cy_off):
    base = Camera.orbit(25, 12, 0.6, fov_deg=35, width=160, height=120)
    K = base.K.copy()
    K[0, 2] += cx_off
    K[1, 2] += cy_off
    cam = Camera(K, base.width, base.height, base.R, base.t)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, (50, 3))
    uv = cam.project(pts)
    assert np.all((uv > -10) & (uv < 170))
    hit = _mitsuba_hit_pixel(cam, uv, pts)
    err_px = np.linalg.norm(cam.project(hit) - uv, axis=1)
    err_m = np.linalg.norm(hit - pts, axis=1)
    assert err_m.max() < 1e-5, err_m.max()
    assert err_px.max() < 0.01, err_px.max()


def test_orbit_and_look_at_axes():
    front = Camera.orbit(0, 0, 1.0)
    assert np.allclose(front.center, [0, 0, 1])
    # image right is the subject's left (+X), image down is world -Y
    assert np.allclose(front.R[0], [1, 0, 0]) and np.allclose(front.R[1], [0, -1, 0])
    left = Camera.orbit(90, 0, 1.0)
    assert np.allclose(left.center, [1, 0, 0], atol=1e-12)
    up = Camera.orbit(0, 30, 1.0)
    assert up.center[1] > 0
    uv = front.project(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]))
    assert np.allclose(uv[0], [255.5, 255.5])
    assert uv[1, 0] > uv[0, 0] and uv[2, 1] < uv[0, 1]


def test_focal_mm_and_fov_agree():
    a = Camera.from_focal_mm(26.0, 36.0, 400, 300)
    fov = np.degrees(2 * np.arctan(18.0 / 26.0))
    b = Camera.from_fov(fov, 400, 300)
    assert np.allclose(a.K, b.K)
    assert abs(a.mitsuba_fov_x() - fov) < 1e-9


def test_json_round_trip():
    cam = Camera.orbit(-30, 5, 0.7, width=64, height=48)
    back = Camera.from_json(cam.to_json())
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.R, cam.R) and np.array_equal(back.t, cam.t)
    assert (back.width, back.height) == (64, 48)


def test_pixel_rays_pass_through_projected_points():
    cam = Camera.orbit(40, -10, 0.5, width=32, height=24)
    p = np.array([[0.02, 0.03, -0.01]])
    o, d = cam.pixel_rays(cam.project(p))
    closest = o + ((p - o) * d).sum(1, keepdims=True) * d
    assert np.linalg.norm(closest - p) < 1e-12


@pytest.mark.parametrize("kwargs,msg", [
    (dict(K=np.eye(2)), "expected finite (3, 3) intrinsics"),
    (dict(R=2 * np.eye(3)), "R must be a rotation"),
    (dict(width=0), "width must be a positive integer"),
    (dict(t=np.zeros(2)), "expected finite (3,) translation"),
])
def test_validation_messages(kwargs, msg):
    good = dict(K=Camera.from_fov(30, 8, 8).K, width=8, height=8, R=np.eye(3), t=np.zeros(3))
    good.update(kwargs)
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        Camera(**good)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="fov must be in"):
        Camera.from_fov(0, 8, 8)
    with pytest.raises(ValueError, match="eye and target coincide"):
        Camera.look_at((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="expected keys"):
        Camera.from_json("{}")
    non_square = Camera(np.array([[10.0, 0, 4], [0, 12.0, 4], [0, 0, 1]]), 8, 8, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="fx == fy"):
        non_square.mitsuba_fov_x()
