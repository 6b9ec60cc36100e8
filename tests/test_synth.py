"""Synthetic ground truth (mitsuface.synth) and the evaluate CLI on it."""
import json
import subprocess
import sys

import numpy as np
import pytest

from mitsuface.camera import Camera
from mitsuface.synth import VIEW_YAW, head_lighting, rotate_environment_yaw, synthesize, truth_digest, world_environment
from mitsuface.template import load_template

SMALL = dict(size=96, spp=4, views=("front", "left90"))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "mitsuface", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "seed3"
    synthesize(3, out, stereo=True, with_depth_scan=True, progress=False, **SMALL)
    return out


def test_same_seed_gives_byte_identical_truth(capture, tmp_path):
    again = synthesize(3, tmp_path / "again", stereo=True, with_depth_scan=True, progress=False, **SMALL)
    assert truth_digest(capture) == truth_digest(again)
    for name in ("front.jpg", "left90_stereo.jpg", "depth_scan.ply"):
        assert (capture / "capture" / name).read_bytes() == (again / "capture" / name).read_bytes()
    other = synthesize(4, tmp_path / "other", progress=False, **SMALL)
    assert truth_digest(other)["mesh.ply"] != truth_digest(capture)["mesh.ply"]


def test_layout_and_intrinsics_only_in_capture(capture):
    cams = json.loads((capture / "capture" / "cameras.json").read_text())["views"]
    assert set(cams) == {"front", "front_stereo", "left90", "left90_stereo"}
    assert "R" not in json.dumps(cams) and "t" not in cams["front"]
    for f in ("mesh.ply", "mesh.obj", "albedo.exr", "albedo.png", "albedo_mask.png", "lighting.json", "views.json",
              "labels_front.png", "labels_left90.png", "landmarks.json", "landmarks_3d.json",
              "weights.json", "displacement.npy", "vertex_regions.npy"):
        assert (capture / "truth" / f).is_file(), f


def test_subject_is_out_of_template_basis(capture):
    d = np.load(capture / "truth" / "displacement.npy")
    mag = np.linalg.norm(d, axis=1) * 1000
    assert 3.5 < mag.max() < 4.5 and np.median(mag) > 0.05


def test_truth_landmarks_hit_mitsuba_sensor_rays(capture):
    """2-D truth landmarks, traced back through Mitsuba's own sensor rays, land on the 3-D
    landmarks within 0.5 px (independent of Camera.project)."""
    from mitsuface.backend import mitsuba
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.scene import build_head_scene
    mi = mitsuba()
    lm = json.loads((capture / "truth" / "landmarks.json").read_text())
    views = json.loads((capture / "truth" / "views.json").read_text())
    mesh = load_mesh_file(capture / "truth" / "mesh.ply")
    p3 = np.asarray(json.loads((capture / "truth" / "landmarks_3d.json").read_text()))
    t = load_template()
    mesh = t.mesh.with_vertices(mesh.vertices)
    checked = 0
    for view in ("front", "left90"):
        cam = Camera.from_json(views[view]["camera"])
        scene = build_head_scene(mesh, np.full((4, 4, 3), 0.5, np.float32), cam, "ambient", spp=1)
        sensor = scene.sensors()[0]
        xy = np.asarray(lm["views"][view]["xy"])
        vis = np.asarray(lm["views"][view]["visible"])
        assert vis.sum() >= (10 if view == "front" else 2)
        # a landmark is a vertex; a ray exactly through a vertex can slip between its
        # triangles, so take the nearest hit of rays 0.05 px around the landmark
        err_m = np.full(int(vis.sum()), np.inf)
        for off in ((0, 0), (0.05, 0), (-0.05, 0), (0, 0.05), (0, -0.05)):
            pos = mi.Point2f(((xy[vis, 0] + 0.5 + off[0]) / cam.width).astype(np.float32),
                             ((xy[vis, 1] + 0.5 + off[1]) / cam.height).astype(np.float32))
            ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
            si = scene.ray_intersect(ray)
            hit = np.array(si.p).T
            err_m = np.minimum(err_m, np.linalg.norm(hit - p3[vis], axis=1))
        z = cam.to_camera(p3[vis])[:, 2]
        err_px = err_m * cam.fx / z
        assert np.all(np.isfinite(err_px)) and err_px.max() < 0.5, err_px
        checked += int(vis.sum())
    assert checked >= 12


def test_label_maps_hold_face_regions(capture):
    import cv2
    t = load_template()
    lab = cv2.imread(str(capture / "truth" / "labels_front.png"), cv2.IMREAD_UNCHANGED)
    assert lab.shape == (96, 96)
    for name in ("skin", "nose", "upper_lip", "eye_left", "eye_right"):
        assert (lab == t.region_id(name)).any(), name
    side = cv2.imread(str(capture / "truth" / "labels_left90.png"), cv2.IMREAD_UNCHANGED)
    assert (side == t.region_id("ears")).any()
    assert (lab == 255).mean() > 0.2  # background present


def test_lighting_is_fixed_in_world_while_head_turns():
    env = world_environment("env", 7, height=32)
    # turning the head by 90° and back is the identity (up to resampling)
    back = rotate_environment_yaw(rotate_environment_yaw(env, 90.0), -90.0)
    assert np.abs(back - env).max() < 1e-4
    a = head_lighting("sh", env, 0.0).coeffs
    b = head_lighting("sh", env, VIEW_YAW["left90"]).coeffs
    assert np.allclose(a[0], b[0], rtol=1e-3)          # DC unchanged by a rotation
    assert np.abs(a[1:4] - b[1:4]).max() > 0.05        # the directional part turns


def test_depth_scan_is_rough_but_on_the_surface(capture):
    from mitsuface.evaluate import load_mesh_file, scan_to_mesh
    raw = (capture / "capture" / "depth_scan.ply").read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    pts = np.frombuffer(body, "<f4").reshape(-1, 3).astype(np.float64)
    assert len(pts) > 1000
    cam = Camera.from_json(json.loads((capture / "truth" / "views.json").read_text())["depth_scan"]["camera"])
    world = (pts - cam.t) @ cam.R            # camera → world: R^T (x - t)
    mesh = load_mesh_file(capture / "truth" / "mesh.ply")
    d = scan_to_mesh(world, mesh.vertices, mesh.faces) * 1000
    assert 0.1 < np.median(d) < 2.0          # noisy, yet within mm of the truth surface


def test_evaluate_truth_against_itself_and_template(capture, tmp_path):
    r = _cli("evaluate", "--pred", str(capture / "truth" / "mesh.ply"), "--truth", str(capture), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["geometry"]["median_mm"] < 0.005 and res["geometry_visible"]["median_mm"] < 0.005
    assert 0.3 < res["geometry_visible"]["visible_fraction_of_crop"] < 0.95
    from mitsuface.synth import write_mesh_files
    write_mesh_files(load_template().mesh, tmp_path)
    r = _cli("evaluate", "--pred", str(tmp_path / "mesh.ply"), "--truth", str(capture), "--json",
             "--heatmap", str(tmp_path / "heat.png"))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["geometry"]["median_mm"] > 0.3
    assert (tmp_path / "heat.png").stat().st_size > 1000


@pytest.mark.parametrize("args,needle", [
    (["synth", "--seed", "1", "--views", "front,up45"], "up45"),
    (["synth", "--seed", "1", "--views", ","], "--views"),
    (["synth", "--seed", "1", "--expression", "nosuch=1"], "nosuch"),
])
def test_synth_bad_input(tmp_path, args, needle):
    r = _cli(*args, "--out", str(tmp_path / "x"), "--size", "64", "--spp", "1")
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_synth_never_overwrites(tmp_path):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    r = _cli("synth", "--seed", "1", "--out", str(out), "--size", "64", "--spp", "1")
    assert r.returncode == 2 and "not empty" in r.stderr
    assert (out / "keep.txt").read_text() == "user data" and len(list(out.iterdir())) == 1


def test_evaluate_albedo_against_truth(capture, tmp_path):
    """The truth albedo scores perfectly (even scaled: one gain per channel); the template's
    default albedo does not."""
    from mitsuface.imageio import load_image, save_exr
    truth = load_image(capture / "truth" / "albedo.exr")
    save_exr(tmp_path / "scaled.exr", 0.6 * truth)
    save_exr(tmp_path / "template.exr", load_template().albedo)
    res = {}
    for name in ("scaled", "template"):
        r = _cli("evaluate", "--pred", str(capture / "truth" / "mesh.ply"), "--truth", str(capture),
                 "--pred-albedo", str(tmp_path / f"{name}.exr"), "--json")
        assert r.returncode == 0, r.stderr
        res[name] = json.loads(r.stdout)["texture"]
    assert res["scaled"]["delta_e2000_mean"] < 0.05 and res["scaled"]["psnr_db"] > 60
    assert res["template"]["delta_e2000_mean"] > 2.0 and res["template"]["psnr_db"] < 35


def test_evaluate_bad_input(capture, tmp_path):
    r = _cli("evaluate", "--pred", str(capture / "truth" / "mesh.ply"), "--truth", str(tmp_path))
    assert r.returncode == 2 and "mesh.ply" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\n"
                     "property list uchar int vertex_indices\nend_header\n")
    r = _cli("evaluate", "--pred", str(empty), "--truth", str(capture))
    assert r.returncode == 2 and "empty" in r.stderr.lower() and len(r.stderr.strip().splitlines()) == 1


ICT = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "ict-facekit"


@pytest.mark.skipif(not ICT.is_dir(), reason="../shared/ict-facekit absent")
def test_ict_template_as_truth_source(tmp_path):
    """Truth can come from another model than the one being fitted (ICT light-stage identities)."""
    out = synthesize(5, tmp_path / "ict", template=str(ICT), progress=False, size=64, spp=2,
                     views=("front",))
    subj = json.loads((out / "truth" / "subject.json").read_text())
    assert subj["template"] == "ict-facekit"
    from mitsuface.evaluate import load_mesh_file
    m = load_mesh_file(out / "truth" / "mesh.ply")
    assert m.n_vertices == load_template(str(ICT)).mesh.n_vertices
    lm = json.loads((out / "truth" / "landmarks.json").read_text())
    assert sum(lm["views"]["front"]["visible"]) >= 10
