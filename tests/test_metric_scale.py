"""Metric scale from the dual camera (mitsuface.metric_scale): a known scale is recovered."""
import json

import numpy as np
import pytest

from mitsuface.camera import Camera


@pytest.fixture(scope="module")
def stereo_subject(tmp_path_factory):
    """Seed 5, front + left45 with their second images, 256 px."""
    from mitsuface.synth import synthesize
    root = tmp_path_factory.mktemp("stereo")
    return synthesize(5, root / "subject", views=("front", "left45"), size=256, spp=8,
                      stereo=True, progress=False)


def _views(subj, head_scale: float, baseline_m: float):
    """StereoViews of the truth head shrunk by 1/head_scale with its cameras (same images)."""
    import cv2
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.metric_scale import scaled_camera, stereo_view
    mesh = load_mesh_file(subj / "truth" / "mesh.ply")
    small = mesh.with_vertices((mesh.vertices / head_scale).astype(np.float32))
    views = json.loads((subj / "truth" / "views.json").read_text())
    out = []
    for v in ("front", "left45"):
        cam = scaled_camera(Camera.from_json(views[v]["camera"]), 1.0 / head_scale)
        p1 = cv2.cvtColor(cv2.imread(str(subj / "capture" / f"{v}.jpg")), cv2.COLOR_BGR2RGB)
        p2 = cv2.cvtColor(cv2.imread(str(subj / "capture" / f"{v}_stereo.jpg")), cv2.COLOR_BGR2RGB)
        face = cv2.imread(str(subj / "truth" / f"labels_{v}.png"), cv2.IMREAD_UNCHANGED) != 255
        out.append(stereo_view(p1, p2, small, cam, face, baseline_m, erode_px=3))
    return out


def test_synth_writes_the_baseline(stereo_subject):
    from mitsuface.pipeline import stereo_baseline
    from mitsuface.synth import STEREO_BASELINE_M
    assert stereo_baseline(stereo_subject) == STEREO_BASELINE_M
    assert (stereo_subject / "capture" / "front_stereo.jpg").is_file()


def test_a_known_head_scale_is_recovered(stereo_subject):
    """The images cannot tell a head 4 % smaller seen from 4 % nearer; the disparity can."""
    from mitsuface.metric_scale import estimate_stereo_scale
    from mitsuface.synth import STEREO_BASELINE_M
    s, info = estimate_stereo_scale(_views(stereo_subject, 1.04, STEREO_BASELINE_M))
    assert s is not None, info
    assert abs(s - 1.04) < 0.006, (s, info)
    assert info["used"] == [0, 1]
    # s scales with the assumed baseline (d = f B / (s z)): a 5 % longer one reads 5 % larger
    s_b, _ = estimate_stereo_scale(_views(stereo_subject, 1.0, 1.05 * STEREO_BASELINE_M))
    assert abs(s_b - 1.05) < 0.006, s_b


def test_only_the_chosen_views_set_the_head_scale(stereo_subject):
    """scale_from: profile views placed from a prior get their own s_k (their depth) but do not
    vote on the head's size."""
    from mitsuface.metric_scale import estimate_stereo_scale
    from mitsuface.synth import STEREO_BASELINE_M
    views = _views(stereo_subject, 1.04, STEREO_BASELINE_M)
    s, info = estimate_stereo_scale(views, scale_from=[1])
    assert info["used"] == [0, 1] and info["scale_used"] == [1]
    assert s == info["views"][1]["s_view"] and "s_view" in info["views"][0]
    none, info = estimate_stereo_scale(views, scale_from=[])
    assert none is None and "reason" in info and info["used"] == [0, 1]


def test_one_camera_placed_too_far_is_put_back(stereo_subject):
    """A silhouette fit can put one view's camera too far while the head has the right size;
    that view's own s_k (not the capture's median) returns it to the true distance."""
    import cv2
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.metric_scale import estimate_stereo_scale, scaled_camera, stereo_view, view_cameras
    from mitsuface.synth import STEREO_BASELINE_M
    subj = stereo_subject
    mesh = load_mesh_file(subj / "truth" / "mesh.ply")
    truth = json.loads((subj / "truth" / "views.json").read_text())
    cams = {v: Camera.from_json(truth[v]["camera"]) for v in ("front", "left45")}
    est = {"front": scaled_camera(cams["front"], 1.03), "left45": cams["left45"]}
    svs = []
    for v in ("front", "left45"):
        p1 = cv2.cvtColor(cv2.imread(str(subj / "capture" / f"{v}.jpg")), cv2.COLOR_BGR2RGB)
        p2 = cv2.cvtColor(cv2.imread(str(subj / "capture" / f"{v}_stereo.jpg")), cv2.COLOR_BGR2RGB)
        face = cv2.imread(str(subj / "truth" / f"labels_{v}.png"), cv2.IMREAD_UNCHANGED) != 255
        svs.append(stereo_view(p1, p2, mesh, est[v], face, STEREO_BASELINE_M, erode_px=3))
    s, info = estimate_stereo_scale(svs)
    # the head has its true size here (s = 1); the median of these two views would not know it
    rec = {"scale": 1.0, "stereo_views": ["front", "left45"], **info,
           "unscaled_poses": {v: json.loads(c.to_json()) for v, c in est.items()}}
    new = view_cameras(rec)
    for v in ("front", "left45"):
        err_mm = 1e3 * np.linalg.norm(new[v].t - cams[v].t)
        assert err_mm < 2.0, (v, err_mm, info)
        assert np.allclose(new[v].R, cams[v].R)
    # placed 3 % too far: ~18 mm before
    assert 1e3 * np.linalg.norm(est["front"].t - cams["front"].t) > 15.0


def test_a_view_whose_head_misses_the_face_is_skipped(stereo_subject):
    """A failed pose (its head render does not overlap the photo's face: seed 70's right 90°)
    must not stop the capture's scale: that view is skipped with its reason, the others count."""
    from dataclasses import replace
    from mitsuface.metric_scale import estimate_stereo_scale
    from mitsuface.synth import STEREO_BASELINE_M
    views = _views(stereo_subject, 1.04, STEREO_BASELINE_M)
    missed = replace(views[1], mask=np.zeros_like(views[1].mask))
    s, info = estimate_stereo_scale([views[0], missed])
    assert "usable pixels" in info["views"][1]["skipped"] and info["used"] == [0]
    assert s == info["views"][0]["s_view"] and abs(s - 1.04) < 0.01, (s, info)
    none, info = estimate_stereo_scale([missed])
    assert none is None and info["used"] == [] and "reason" in info


def test_no_texture_gives_no_scale():
    from mitsuface.metric_scale import StereoView, estimate_stereo_scale
    flat = np.full((64, 64, 3), 0.5, np.float32)
    z = np.full((64, 64), 0.6)
    m = np.zeros((64, 64), bool)
    m[16:48, 16:48] = True
    s, info = estimate_stereo_scale([StereoView(flat, flat, z, m, 300.0, 0.012)])
    assert s is None and "contrast" in info["reason"]


def test_scaled_camera_keeps_the_image():
    from mitsuface.metric_scale import scaled_camera
    cam = Camera.orbit(30, 5, 0.55, target=(0, 0, 0.03), fov_deg=30, width=256, height=256)
    X = np.random.default_rng(0).normal(0, 0.05, (20, 3))
    assert np.allclose(scaled_camera(cam, 1.07).project(1.07 * X), cam.project(X), atol=1e-9)


def test_bad_baseline_is_a_clear_error(tmp_path):
    from mitsuface.errors import InputError
    from mitsuface.pipeline import stereo_baseline
    (tmp_path / "cameras.json").write_text(json.dumps({"views": {}, "stereo": {"baseline_m": 12}}))
    with pytest.raises(InputError, match="cameras.json.*baseline_m"):
        stereo_baseline(tmp_path)
    (tmp_path / "cameras.json").write_text(json.dumps({"views": {}}))
    assert stereo_baseline(tmp_path) is None
