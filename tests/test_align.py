"""§4.1 rigid alignment (mitsuface.align_rigid) and `mitsuface align`, on a small synthetic capture."""
import json
import subprocess
import sys

import numpy as np
import pytest

from mitsuface.align_rigid import fit_identity_and_poses, initial_pose, pose_change
from mitsuface.camera import Camera
from mitsuface.detect_landmarks import N_LANDMARKS, template_landmark_points
from mitsuface.types import Landmarks


@pytest.fixture(scope="module")
def template():
    from mitsuface.template import load_template
    return load_template("makehuman")


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Seed 3, views front + left45 (with their dual-camera second images), 320 px; plus a
    face-less image and a corrupt JPEG."""
    from mitsuface.synth import synthesize
    root = tmp_path_factory.mktemp("align")
    subj = synthesize(3, root / "subject", views=("front", "left45"), size=320, spp=16,
                      stereo=True, progress=False)
    cap = subj / "capture"
    rng = np.random.default_rng(0)
    import cv2
    cv2.imwrite(str(cap / "blank.jpg"), (rng.uniform(90, 110, (320, 320, 3))).astype(np.uint8))
    (cap / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    cams = json.loads((cap / "cameras.json").read_text())
    cams["views"]["blank"] = cams["views"]["corrupt"] = cams["views"]["front"]
    (cap / "cameras.json").write_text(json.dumps(cams))
    run = root / "run"
    res = subprocess.run([sys.executable, "-m", "mitsuface", "align", str(subj), "--out", str(run)],
                         capture_output=True, text=True)
    return subj, run, res


def test_pnp_recovers_exact_pose(template):
    cam = Camera.orbit(30.0, 5.0, 0.55, target=(0.0, 0.0, 0.03), fov_deg=30.0, width=512, height=512)
    idx, X = template_landmark_points(template)
    xy = np.full((N_LANDMARKS, 2), np.nan)
    xy[idx] = cam.project(X)
    lm = Landmarks(xy=xy, z=np.zeros(N_LANDMARKS), width=512, height=512)
    R, t = initial_pose(lm, template, cam.K)
    d_deg, d_mm = pose_change(Camera(cam.K, 512, 512, R, t), cam)
    assert d_deg < 0.01 and d_mm < 0.01


def test_joint_identity_fit_recovers_shape_and_poses(template):
    """Exact landmarks of a head with identity weights on the fitted targets, seen from three
    views: the per-view PnP on the neutral template is off, the joint fit recovers the poses."""
    from mitsuface.align_rigid import _landmark_basis
    idx, X0, B = _landmark_basis(template)
    sel = np.argsort(-np.sqrt((B ** 2).sum(2).mean(1)))[:10]
    w = np.zeros(len(template.identity_names), np.float32)
    w[sel] = np.random.default_rng(1).normal(0.0, 0.25, 10)
    _, X = template_landmark_points(template, template.shape(identity=w))
    views, truth, err0 = [], [], []
    for yaw, pitch in ((0.0, 3.0), (40.0, -2.0), (-40.0, 1.0)):
        cam = Camera.orbit(yaw, pitch, 0.55, target=(0.0, 0.0, 0.03), fov_deg=30.0,
                           width=512, height=512)
        xy = np.full((N_LANDMARKS, 2), np.nan)
        xy[idx] = cam.project(X)
        lm = Landmarks(xy=xy, z=np.zeros(N_LANDMARKS), width=512, height=512)
        R, t = initial_pose(lm, template, cam.K)
        start = Camera(cam.K, 512, 512, R, t)
        views.append((lm, start))
        truth.append(cam)
        err0.append(pose_change(start, cam)[0])
    w_fit, cams, info = fit_identity_and_poses(views, template, n_identity=10, sigma_w=10.0)
    err = [pose_change(c, tc)[0] for c, tc in zip(cams, truth)]
    assert max(err0) > 0.5, err0  # the neutral template alone does not explain the landmarks
    assert max(err) < 0.1, (err0, err)
    assert max(info["rms_px_after"]) < 0.05
    # (two targets shift the whole face, which the poses' translations absorb: w and the head
    # position are not identifiable from landmarks; the fitted shape up to that shift is)
    _, X_fit = template_landmark_points(template, template.shape(identity=w_fit))
    d = X_fit - X
    assert np.abs(d - d.mean(0)).max() < 3e-4


def test_align_cli_writes_the_run(capture):
    subj, run, res = capture
    assert res.returncode == 0, res.stderr
    for view in ("front", "left45"):
        for f in (f"poses/{view}.json", f"landmarks/{view}.json", f"overlay/{view}.png"):
            assert (run / f).is_file(), f
        Camera.from_json((run / f"poses/{view}.json").read_text())
    assert (run / "lighting.json").is_file() and (run / "summary.json").is_file()
    ident = json.loads((run / "identity.json").read_text())
    assert len(ident["identity"]) == len(ident["identity_names"]) and ident["views"] == ["front", "left45"]
    summ = json.loads((run / "summary.json").read_text())
    assert summ["views"] == ["front", "left45"]
    # the steps' seconds add up to (at most) the run's
    assert set(summ["step_seconds"]) == {"landmarks", "head_and_poses", "views", "metric_scale",
                                         "bundle", "head_fit", "lighting"}
    assert 0 < sum(summ["step_seconds"].values()) <= summ["seconds"] + 0.05
    # A finished run is never overwritten.
    again = subprocess.run([sys.executable, "-m", "mitsuface", "align", str(subj), "--out", str(run)],
                           capture_output=True, text=True)
    assert again.returncode == 2 and "never overwritten" in again.stderr


@pytest.fixture(scope="module")
def bundled(capture, template, tmp_path_factory):
    """A copy of the fixture's run with its bundle adjustment forced (min_px=0): (folder, info,
    the poses before it)."""
    import shutil
    from mitsuface.pipeline import bundle_aligned
    subj, run, _ = capture
    work = tmp_path_factory.mktemp("bundled") / "run"
    shutil.copytree(run, work)
    views = ["front", "left45"]
    before = {v: (run / "poses" / f"{v}.json").read_text() for v in views}
    info = bundle_aligned(work, subj / "capture", template, views, progress=False, min_px=0)
    return work, info, before


def test_bundle_adjustment_step_keeps_the_landmark_poses_and_resumes(capture, template, bundled):
    """mitsuface align skips its cross-view bundle adjustment on these 320-px photos (under
    ALIGN_BUNDLE_MIN_PX: there it made the two cameras' relative pose worse, 2.0 → 2.9°); run
    on a copy of the run regardless, it keeps the landmark poses in poses_landmarks/, writes the
    bundled ones to poses/, is not redone once bundle.json exists, and evaluate reports both.
    (Its accuracy at 1024 px: benchmarks, README.)"""
    import shutil
    from mitsuface.pipeline import bundle_aligned
    subj, run, _ = capture
    assert "under 1024 px" in json.loads((run / "summary.json").read_text())["bundle"]["skipped"]
    assert not (run / "poses_landmarks").exists()
    work, info, before = bundled
    views = ["front", "left45"]
    assert info["bundled_views"] == views and len(info["rounds"]) >= 2
    for v in views:
        assert (work / "poses_landmarks" / f"{v}.json").read_text() == before[v]
        moved = pose_change(Camera.from_json((work / "poses" / f"{v}.json").read_text()),
                            Camera.from_json(before[v]))
        assert moved == pytest.approx((info["change_from_landmarks"][v]["rotation_deg"],
                                       info["change_from_landmarks"][v]["centre_mm"]), abs=1e-3)
    assert max(r["rotation_deg"] for r in info["change_from_landmarks"].values()) > 0.05
    after = {v: (work / "poses" / f"{v}.json").read_text() for v in views}
    assert bundle_aligned(work, subj / "capture", template, views, progress=False, min_px=0) == info
    assert {v: (work / "poses" / f"{v}.json").read_text() for v in views} == after
    from mitsuface.evaluate import evaluate_run
    ev = evaluate_run(work, subj / "truth")
    assert set(ev["before_bundle"]["views"]) == set(views)
    assert ev["before_bundle"]["views"]["front"] != ev["views"]["front"]
    assert "three_view_bundle" not in ev          # no profile joined (none in this capture)
    assert "align_stage_profiles" not in ev       # and none was placed again
    shutil.copytree(work / "poses_landmarks", work / "poses_three_view")   # as if one had
    shutil.copytree(work / "poses_landmarks", work / "poses_prior")        # and been placed again
    ev2 = evaluate_run(work, subj / "truth")
    assert ev2["three_view_bundle"] == ev["before_bundle"] == ev2["align_stage_profiles"]
    shutil.rmtree(work / "poses_three_view")
    shutil.rmtree(work / "poses_prior")
    res = subprocess.run([sys.executable, "-m", "mitsuface", "evaluate", "--run", str(work),
                          "--truth", str(subj)], capture_output=True, text=True)
    r = ev["before_bundle"]["views"]["left45"]
    assert f"left45 before the bundle adjustment: rotation {r['rotation_error_deg']:.2f} deg" in res.stdout


def test_a_second_head_fit_pass_rebundles_on_the_fitted_head_and_resumes(capture, template, bundled,
                                                                          tmp_path, monkeypatch):
    """structure_fit passes = 2 on a bundled copy of the run (320 px, bundle forced): the first
    bundle's poses go to poses_bundle/, poses/ gets the cameras re-bundled on the pass-1 head
    (moved, logged in head_fit.json "passes"), head.ply is written; a finished run is kept, and
    an unfinished one (head_fit.json gone, poses/ already re-bundled) starts again from
    poses_bundle/ and ends with the same poses (to float noise). (Fits cut to 2 re-matches to keep the test short;
    accuracy at 1024 px: benchmarks/align_head_fit.py, README.)"""
    import shutil
    from mitsuface import structure_fit
    subj, _, _ = capture
    work = tmp_path / "run"
    shutil.copytree(bundled[0], work)
    shutil.rmtree(work / "poses_three_view", ignore_errors=True)
    views = ["front", "left45"]
    bundled = {v: (work / "poses" / f"{v}.json").read_text() for v in views}
    fit = structure_fit.fit_displacements
    monkeypatch.setattr(structure_fit, "fit_displacements", lambda *a, **k: fit(*a, **{**k, "iters": 2}))
    info = structure_fit.fit_head_to_structure(work, subj / "capture", template, passes=2)
    assert "skipped" not in info, info
    assert len(info["passes"]) == 1 and info["settings"]["passes"] == 2
    assert {v: (work / "poses_bundle" / f"{v}.json").read_text() for v in views} == bundled
    after = {v: (work / "poses" / f"{v}.json").read_text() for v in views}
    moved = max(pose_change(Camera.from_json(after[v]), Camera.from_json(bundled[v]))[0] for v in views)
    assert moved > 1e-4
    assert moved == pytest.approx(info["passes"][0]["rounds"][0]["max_rotation_deg"], abs=1e-3)
    assert (work / "head.ply").is_file() and json.loads((work / "head_fit.json").read_text()) == info
    from mitsuface.evaluate import evaluate_run
    ev = evaluate_run(work, subj / "truth")                # the first bundle's cameras are reported too
    assert set(ev["first_bundle"]["views"]) == set(views)
    assert ev["first_bundle"]["views"]["front"] != ev["views"]["front"]
    res = subprocess.run([sys.executable, "-m", "mitsuface", "evaluate", "--run", str(work),
                          "--truth", str(subj)], capture_output=True, text=True)
    r = ev["first_bundle"]["views"]["left45"]
    assert (f"left45 first bundle (before the head fit's second pass): rotation "
            f"{r['rotation_error_deg']:.2f} deg") in res.stdout, res.stdout + res.stderr
    assert structure_fit.fit_head_to_structure(work, subj / "capture", template, passes=2) == info
    (work / "head_fit.json").unlink()                     # killed after the re-bundle
    again = structure_fit.fit_head_to_structure(work, subj / "capture", template, passes=2)
    for v in views:   # the same poses (to float noise, far below what the re-bundle moved)
        assert pose_change(Camera.from_json((work / "poses" / f"{v}.json").read_text()),
                           Camera.from_json(after[v]))[0] < 0.01 * moved
    assert again["passes"][0]["rounds"][0]["max_rotation_deg"] == pytest.approx(
        info["passes"][0]["rounds"][0]["max_rotation_deg"], abs=1e-3)


def test_a_refine_run_reuses_the_bundle_only_with_its_settings(tmp_path):
    from dataclasses import replace
    from mitsuface.pipeline import ALIGN_BUNDLE
    from mitsuface.refine_run import RefineConfig, aligned_bundle
    cfg = replace(RefineConfig(), **ALIGN_BUNDLE)
    assert aligned_bundle(tmp_path, ["front", "left45"], cfg) is None        # no bundle.json
    (tmp_path / "bundle.json").write_text(json.dumps(
        {"bundled_views": ["front", "left45"], "settings": ALIGN_BUNDLE}))
    assert aligned_bundle(tmp_path, ["front", "left45"], cfg)["bundled_views"] == ["front", "left45"]
    assert aligned_bundle(tmp_path, ["front", "left45", "right45"], cfg) is None
    assert aligned_bundle(tmp_path, ["front", "left45"], replace(cfg, xview_bundle_rounds=1)) is None
    assert aligned_bundle(tmp_path, ["front", "left45"], replace(cfg, xview_pairs=("front->left45",))) is None
    joined = {"bundled_views": ["front", "left45", "right45", "left90"], "settings": ALIGN_BUNDLE,
              "profile_gate": {"joined": ["left90"], "regauge": {"worst_residual_deg": 0.2}}}
    (tmp_path / "bundle.json").write_text(json.dumps(joined))   # a profile joined, re-gauged
    assert aligned_bundle(tmp_path, ["front", "left45", "right45"], cfg) is not None
    assert aligned_bundle(tmp_path, ["front", "left45", "right45", "right90"], cfg) is None
    del joined["profile_gate"]["regauge"]    # then front/±45° are the four-view bundle's
    (tmp_path / "bundle.json").write_text(json.dumps(joined))
    assert aligned_bundle(tmp_path, ["front", "left45", "right45"], cfg) is None


def test_the_profile_gate_joins_profiles_near_the_front_turned_by_90_degrees():
    """gated_profiles measures each profile camera against the front turned by its nominal yaw:
    4° off joins at 10°, 15° off does not, other views are ignored, gate 0 joins none."""
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.pipeline import gated_profiles
    K = np.array([[800.0, 0, 256], [0, 800.0, 256], [0, 0, 1]])
    front = Camera(K, 512, 512, np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.5]))
    cams = {"left90": yawed_camera(front, 94.0), "right90": yawed_camera(front, -75.0),
            "left45": yawed_camera(front, 45.0)}
    joined, angles = gated_profiles(cams, front, 10.0)
    assert joined == ["left90"]
    assert set(angles) == {"left90", "right90"}
    assert angles["left90"] == pytest.approx(4.0, abs=1e-6) and angles["right90"] == pytest.approx(15.0, abs=1e-6)
    assert gated_profiles(cams, front, 0)[0] == [] and gated_profiles(cams, front, 20.0)[0] == ["left90", "right90"]


def test_a_camera_set_map_carries_cameras_with_the_head_frame():
    """camera_set_map recovers a known rigid head-frame map from three cameras (residual 0);
    moved_camera carries a fourth camera with it, and a head point moved by the map projects to
    the same pixel in the moved camera; with one camera perturbed the residual shows it."""
    from mitsuface.align_rigid import camera_set_map, moved_camera, rotation_angle_deg, yawed_camera
    from mitsuface.camera import Camera
    from scipy.spatial.transform import Rotation
    K = np.array([[800.0, 0, 256], [0, 800.0, 256], [0, 0, 1]])
    front = Camera(K, 512, 512, np.diag([1.0, -1.0, -1.0]), np.array([0.01, -0.02, 0.5]))
    src = {"front": front, "left45": yawed_camera(front, 45.0), "right45": yawed_camera(front, -45.0),
           "left90": yawed_camera(front, 88.0)}
    Q = Rotation.from_rotvec([0.02, -0.04, 0.01]).as_matrix()
    d = np.array([0.003, -0.002, 0.004])
    dst = {v: moved_camera(c, Q, d) for v, c in src.items()}
    Qe, de, worst = camera_set_map(src, dst, ["front", "left45", "right45"])
    assert np.allclose(Qe, Q, atol=1e-9) and np.allclose(de, d, atol=1e-9) and worst < 1e-6
    moved = moved_camera(src["left90"], Qe, de)
    assert rotation_angle_deg(moved.R, dst["left90"].R) < 1e-6
    assert np.allclose(moved.center, dst["left90"].center, atol=1e-9)
    x = np.array([[0.01, 0.02, 0.03]])
    assert np.allclose(moved.project(x @ Q.T + d), src["left90"].project(x), atol=1e-6)
    dst["right45"] = yawed_camera(dst["right45"], 2.0)
    assert camera_set_map(src, dst, ["front", "left45", "right45"])[2] > 1.0


def test_profiles_are_carried_only_when_the_two_bundles_agree():
    """regauge_profiles: a five-view set that is the three-view one moved rigidly carries its
    profile onto the three-view frame (the moved profile = the three-view frame's one, front/±45°
    kept as they were); with one of its front/±45° turned by 1° more than the others (beyond
    PROFILE_REGAUGE_MAX_DEG) it is rejected and nothing is carried."""
    from mitsuface.align_rigid import moved_camera, rotation_angle_deg, yawed_camera
    from mitsuface.camera import Camera
    from mitsuface.pipeline import PROFILE_REGAUGE_MAX_DEG, regauge_profiles
    from scipy.spatial.transform import Rotation
    K = np.array([[800.0, 0, 256], [0, 800.0, 256], [0, 0, 1]])
    front = Camera(K, 512, 512, np.diag([1.0, -1.0, -1.0]), np.array([0.01, -0.02, 0.5]))
    three = {"front": front, "left45": yawed_camera(front, 45.0), "right45": yawed_camera(front, -45.0)}
    truth_left90 = yawed_camera(front, 88.0)
    Q = Rotation.from_rotvec([0.03, -0.05, 0.02]).as_matrix()
    d = np.array([0.004, -0.002, 0.006])
    five = {v: moved_camera(c, Q, d) for v, c in {**three, "left90": truth_left90}.items()}
    cams, info = regauge_profiles(five, three, ["left90"])
    assert not info["rejected"] and info["worst_residual_deg"] < 1e-6
    assert info["set_rotation_deg"] == pytest.approx(np.degrees(np.linalg.norm([0.03, -0.05, 0.02])), abs=1e-3)
    assert all(cams[v] is three[v] for v in three)
    assert rotation_angle_deg(cams["left90"].R, truth_left90.R) < 1e-4
    assert np.allclose(cams["left90"].center, truth_left90.center, atol=1e-9)
    five["right45"] = yawed_camera(five["right45"], 3.0 * PROFILE_REGAUGE_MAX_DEG)
    cams, info = regauge_profiles(five, three, ["left90"])
    assert cams is None and info["rejected"] and info["worst_residual_deg"] > PROFILE_REGAUGE_MAX_DEG


def test_stereo_pairs_give_the_run_its_metric_scale(capture, template):
    from mitsuface.evaluate import align_rigid_landmarks, face_crop, load_mesh_file
    from mitsuface.metric_scale import scaled_camera
    from mitsuface.pipeline import _metric_scale
    from mitsuface.project_photons import fitted_head
    subj, run, _ = capture
    ident = json.loads((run / "identity.json").read_text())
    rec = json.loads((run / "metric_scale.json").read_text())
    s = ident["scale"]
    assert s is not None and s == rec["scale"] and rec["stereo_views"] == ["front", "left45"]
    assert json.loads((run / "summary.json").read_text())["metric_scale"] == s
    for view, unscaled in rec["unscaled_poses"].items():
        # every pose t → s t + (s_k − s) c̄ (its own stereo depth where its curve counted)
        k = rec["stereo_views"].index(view) if view in rec["stereo_views"] else None
        cam = Camera.from_json((run / "poses" / f"{view}.json").read_text())
        ref = scaled_camera(Camera.from_json(json.dumps(unscaled)), s)
        if k in rec["used"]:
            per = rec["views"][k]
            ref_t = ref.t + (per["s_view"] - s) * np.asarray(per["centroid_m"])
        else:
            ref_t = ref.t
        assert np.allclose(cam.t, ref_t) and np.allclose(cam.R, ref.R)
        moved = json.loads((run / "summary.json").read_text())["stereo_depth_moved_mm"][view]
        assert abs(moved - 1e3 * np.linalg.norm(ref_t - ref.t)) < 0.01
    # the fitted head has the truth's size: the similarity onto the truth face needs ~no scale
    # (this seed's prior-sized fit is already within 0.3 %; the benchmark has the harder ones)
    truth = np.asarray(load_mesh_file(subj / "truth" / "mesh.ply").vertices, np.float64)
    crop = face_crop(truth, truth[np.argmax(truth[:, 2])])
    fit = np.asarray(fitted_head(run, template).vertices, np.float64)
    k_after = align_rigid_landmarks(fit[crop], truth[crop], scale=True)[2]
    assert abs(k_after - 1) < 0.006, (s, k_after)
    # metric=False: the landmark-fitted head before the scale (benchmarks' reference)
    unscaled = np.asarray(fitted_head(run, template, metric=False).vertices, np.float64)
    assert np.allclose(s * unscaled, fit, atol=1e-6) and abs(s - 1) > 1e-4
    # finished: applying it again changes nothing
    assert _metric_scale(run, subj, template, ident, ["front", "left45"], False) == ident


def test_a_corrupt_second_image_is_named_and_the_other_pair_used(capture, template, tmp_path, capsys):
    import shutil
    from mitsuface.pipeline import _metric_scale
    subj, run, _ = capture
    cap = tmp_path / "cap"
    shutil.copytree(subj / "capture", cap)
    (cap / "front_stereo.jpg").write_bytes(b"\xff\xd8 broken")
    run2 = tmp_path / "run"
    shutil.copytree(run, run2)
    (run2 / "metric_scale.json").unlink()
    ident = json.loads((run2 / "identity.json").read_text())
    ident.pop("scale")
    out = _metric_scale(run2, cap, template, ident, ["front", "left45"], False)
    err = capsys.readouterr().err
    assert "front_stereo.jpg" in err and "not used for the scale" in err
    rec = json.loads((run2 / "metric_scale.json").read_text())
    assert out["scale"] is not None and rec["used"] == [0] and len(rec["views"]) == 1
    assert rec["stereo_views"] == ["left45"] and rec["unreadable"] == ["front"]


def test_bad_views_get_one_message_and_the_others_go_on(capture):
    subj, run, res = capture
    err = [ln for ln in res.stderr.splitlines() if "mitsuface: align:" in ln]
    assert any("blank.jpg" in ln and "no face found" in ln for ln in err), res.stderr
    assert sum("corrupt.jpg" in ln for ln in err) == 1, res.stderr
    assert not (run / "poses" / "blank.json").exists()


def test_pose_errors_against_truth(capture):
    subj, run, _ = capture
    from mitsuface.evaluate import evaluate_run
    ev = evaluate_run(run, subj / "truth")["views"]
    for view in ("front", "left45"):
        # Seed 3 is a hard one (front pitch error ~6–8° even on the subject's true shape: the
        # tracker's own bias); loose bounds here, medians over seeds in benchmarks/align.py.
        assert ev[view]["rotation_error_deg"] <= 10.0, ev[view]
        assert ev[view]["translation_error_mm"] <= 40.0, ev[view]
        # camera-centre error ≈ rotation error × 0.5–0.6 m distance (rotation about the head)
        assert ev[view]["position_error_mm"] <= 100.0, ev[view]
    # the text report gives both frames, with the numbers evaluate_run computed
    res = subprocess.run([sys.executable, "-m", "mitsuface", "evaluate", "--run", str(run),
                          "--truth", str(subj)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    lines = {ln.split(":")[0]: ln for ln in res.stdout.splitlines()}
    for view in ("front", "left45"):
        r = ev[view]
        assert f"translation {r['translation_error_mm']:.1f} mm" in lines[view]
        assert (f"relative to the fitted head {r['rotation_error_deg_head_aligned']:.2f} deg, "
                f"{r['translation_error_mm_head_aligned']:.1f} mm") in lines[view]


def test_own_view_texture_keeps_the_pose_true_texture_corrects_it(template):
    """The bias that makes refine_poses_crossview slide on *another* view's texture: a photo
    projected from a wrong pose and rendered from that pose reproduces the photo, so the sliding
    step stays at the wrong pose; with the true texture it moves towards the truth."""
    from mitsuface.align_rigid import (project_view_texture, refine_pose_sliding,
                                       render_for_tracker, yawed_camera)
    truth = Camera.orbit(0.0, 0.0, 0.55, target=(0.0, 0.0, 0.03), fov_deg=30.0, width=320, height=320)
    photo, _ = render_for_tracker(template.mesh, template.albedo, truth)
    wrong = yawed_camera(truth, 4.0)
    tex, cov = project_view_texture(photo, template.mesh, wrong, template.albedo, 256)
    assert tex.shape == (256, 256, 3) and cov.max() > 0.99 and np.isfinite(tex).all()
    own, _ = refine_pose_sliding(photo, template.mesh, tex, wrong, iters=1)
    good, _ = refine_pose_sliding(photo, template.mesh, template.albedo, wrong, iters=2)
    e0 = pose_change(wrong, truth)[0]
    assert pose_change(own, wrong)[0] < 0.5 * e0, (e0, pose_change(own, truth))
    assert pose_change(good, truth)[0] < 0.5 * e0, (e0, pose_change(good, truth))


def test_crossview_without_a_front_view_keeps_the_poses(template):
    from mitsuface.align_rigid import refine_poses_crossview
    cam = Camera.orbit(30.0, 0.0, 0.55, fov_deg=30.0, width=64, height=64)
    cams, diag = refine_poses_crossview({"left45": (np.zeros((64, 64, 3), np.uint8), None, cam)},
                                        template.mesh, template.albedo)
    assert cams == {"left45": cam} and diag == {"left45": []}


def test_region_alignment_recovers_pose_and_head(template):
    """Dense stage (refine_poses_regions) on exact region masks of a head with identity weights
    seen from two views, started from the neutral head and poses 3° / 8 mm off: the poses come
    back within a fraction of the start error."""
    from mitsuface.align_rigid import REGION_TERMS, refine_poses_regions, region_mask
    from mitsuface.project_photons import render_segmentation
    B = template.identity_basis
    sel = np.argsort(-np.sqrt((B ** 2).sum(2).mean(1)))[:8]
    w = np.zeros(len(template.identity_names), np.float32)
    w[sel] = np.random.default_rng(2).normal(0.0, 0.05, 8)
    head = template.mesh.with_vertices(template.shape(identity=w).astype(np.float32))
    views, truth = [], []
    for yaw, pitch, dyaw, dpitch in ((0.0, 2.0, 2.5, -2.0), (40.0, -2.0, -2.0, 2.5)):
        cam = Camera.orbit(yaw, pitch, 0.55, target=(0.0, 0.0, 0.03), fov_deg=30.0,
                           width=192, height=192)
        start = Camera.orbit(yaw + dyaw, pitch + dpitch, 0.558, target=(0.0, 0.0, 0.03),
                             fov_deg=30.0, width=192, height=192)
        seg = render_segmentation(template, head, cam)
        views.append(({k: region_mask(seg, k) for k in REGION_TERMS}, start))
        truth.append(cam)
    w_fit, cams, info = refine_poses_regions(views, template, np.zeros_like(w), n_identity=8,
                                             sigma_w=0.2)
    for (_, start), cam, tc in zip(views, cams, truth):
        d0, d1 = pose_change(start, tc), pose_change(cam, tc)
        assert d0[0] > 2.5 and d1[0] < 0.3 * d0[0], (d0, d1)
        assert np.linalg.norm(cam.t - tc.t) < 0.5 * np.linalg.norm(start.t - tc.t)
    assert info["cost"][-1] < info["cost"][0]


def test_colour_regions_find_the_photo_outline_not_the_seed(template):
    """Lips and eyes re-found by colour in a textured render, seeded by the segmentation of a
    pose 2.5° off: the result overlaps the true regions better than the seed does."""
    from mitsuface.align_rigid import colour_regions, region_mask, render_for_tracker, yawed_camera
    from mitsuface.project_photons import render_segmentation
    truth = Camera.orbit(0.0, 0.0, 0.5, target=(0.0, 0.0, 0.03), fov_deg=30.0, width=256, height=256)
    photo, _ = render_for_tracker(template.mesh, template.albedo, truth)
    seg_true = render_segmentation(template, template.mesh, truth)
    seed = render_segmentation(template, template.mesh, yawed_camera(truth, 2.5))
    found = colour_regions(photo, seed, seg_true > 0)
    iou = lambda a, b: (a & b).sum() / max((a | b).sum(), 1)  # noqa: E731
    for name in ("lips", "eye_left", "eye_right"):
        t_m, s_m = region_mask(seg_true, name), region_mask(seed, name)
        assert iou(found[name], t_m) > iou(s_m, t_m) + 0.1, (name, iou(found[name], t_m), iou(s_m, t_m))


def test_label_edge_is_the_scalp_and_neck_line_not_the_cheeks(template):
    """_label_edge of a frontal render's face silhouette: over the central half of the columns
    the outline above the eyes (forehead/scalp) and below the mouth (chin/neck) is all label
    edge; between eyes and mouth (cheeks against the background; the ears' attachment is a
    label edge) at most a fifth of the outline is."""
    from mitsuface.align_rigid import _inner_boundary, _label_edge, region_mask
    from mitsuface.project_photons import render_segmentation
    from mitsuface.render import raycast
    cam = Camera.orbit(0.0, 0.0, 0.55, target=(0.0, 0.0, 0.03), fov_deg=30.0, width=192, height=192)
    seg = render_segmentation(template, template.mesh, cam)
    face = region_mask(seg, "face")
    edge = _label_edge(face, raycast(template.mesh, cam)["face_id"] >= 0)
    b = _inner_boundary(face)
    assert edge.any() and not (edge & ~b).any()
    ey = np.nonzero(region_mask(seg, "eye_left") | region_mask(seg, "eye_right"))[0].mean()
    ly = np.nonzero(region_mask(seg, "lips"))[0].mean()
    ys, xs = np.nonzero(face)
    cen = np.zeros_like(b)
    cen[:, int(np.median(xs) - np.ptp(xs) / 4):int(np.median(xs) + np.ptp(xs) / 4) + 1] = True
    top, bot, mid = cen.copy(), cen.copy(), np.zeros_like(b)
    top[int(ey):] = False
    bot[:int(ly)] = False
    mid[int(ey):int(ly)] = True
    for m in (top, bot):
        assert (b & m).sum() > 10 and (edge & m).sum() == (b & m).sum()
    assert (b & mid).sum() > 50 and (edge & mid).sum() < 0.2 * (b & mid).sum()


def test_label_edge_weight_discounts_a_wrong_scalp_line(template):
    """A photo silhouette whose top (the forehead/scalp label edge) sits 6 px too high pulls the
    pose off the truth with every outline pixel counted alike; with the label edges weighted 0
    the contour against the background and the inner regions keep it closer to the truth.
    Bad weights raise InputError."""
    from mitsuface.align_rigid import REGION_TERMS, refine_poses_regions, region_mask
    from mitsuface.errors import InputError
    from mitsuface.project_photons import render_segmentation
    cam = Camera.orbit(0.0, 0.0, 0.55, target=(0.0, 0.0, 0.03), fov_deg=30.0, width=192, height=192)
    seg = render_segmentation(template, template.mesh, cam)
    tg = {k: region_mask(seg, k) for k in REGION_TERMS}
    face = tg["face"]
    top = np.zeros_like(face)
    top[:int(np.nonzero(face)[0].min() + 0.2 * np.ptp(np.nonzero(face)[0]))] = True
    shifted = np.zeros_like(face)
    shifted[:-6] = face[6:]
    tg["face"] = face | (shifted & top)            # the top of the outline 6 px higher
    w0 = np.zeros(len(template.identity_names), np.float32)
    err = {}
    for wt in (1.0, 0.0):
        _, (c,), _ = refine_poses_regions([(tg, cam)], template, w0, n_identity=0,
                                          label_edge_weight=wt)
        err[wt] = pose_change(c, cam)
    assert err[1.0][0] > 0.3 and err[0.0][0] < 0.5 * err[1.0][0], err
    with pytest.raises(InputError):
        refine_poses_regions([(tg, cam)], template, w0, n_identity=0, label_edge_weight=-1.0)


def test_downscale_capture_scales_images_and_intrinsics(capture, tmp_path):
    """downscale_capture: photos larger than max_size are resized (longer side = max_size) with
    intrinsics that project a point where the full-size camera does, scaled (pixel centres);
    an image OpenCV cannot read is copied byte for byte; nothing is written when every image fits."""
    import cv2
    from mitsuface.pipeline import downscale_capture
    subj, _, _ = capture
    src = subj / "capture"
    assert downscale_capture(subj, tmp_path / "none", 320) == subj and not (tmp_path / "none").exists()
    dst = downscale_capture(subj, tmp_path / "small", 160)
    assert dst == tmp_path / "small" and not (tmp_path / "small.partial").exists()
    for name in ("front.jpg", "left45.jpg", "front_stereo.jpg", "blank.jpg"):
        assert cv2.imread(str(dst / name)).shape == (160, 160, 3), name
    assert (dst / "corrupt.jpg").read_bytes() == (src / "corrupt.jpg").read_bytes()
    a = json.loads((src / "cameras.json").read_text())
    b = json.loads((dst / "cameras.json").read_text())
    assert b["stereo"] == a["stereo"] and b["downscaled"]["factors"]["front"] == 0.5
    X = np.array([[0.01, 0.03, 0.08], [-0.04, -0.02, 0.05]])
    R, t = np.eye(3), np.array([0.0, 0.0, 0.5])
    for v in ("front", "front_stereo"):
        full = Camera(np.array([[a["views"][v]["fx"], 0, a["views"][v]["cx"]],
                                [0, a["views"][v]["fy"], a["views"][v]["cy"]], [0, 0, 1]]), 320, 320, R, t)
        c = b["views"][v]
        small = Camera(np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1]]),
                       c["width"], c["height"], R, t)
        assert (c["width"], c["height"]) == (160, 160)
        assert np.allclose(small.project(X), (full.project(X) + 0.5) * 0.5 - 0.5, atol=1e-9)
    # a second call (a resumed run) uses what is there
    assert downscale_capture(subj, dst, 160) == dst


def test_align_max_size_aligns_a_large_capture_like_the_small_one(capture, tmp_path):
    """The fixture's photos upscaled ×2 (640 px, intrinsics scaled) and aligned with
    ``--max-size 320``: the run works on its own 320-px copy (poses at 320 px, every later stage
    pointed at OUT/capture/), and the cameras match the run on the original 320-px photos
    (measured 0.13° and 0.8–1.1 mm apart: resampling and JPEG; bound 0.5°, 5 mm)."""
    import cv2
    from mitsuface.evaluate import evaluate_run
    subj, run, _ = capture
    src, big = subj / "capture", tmp_path / "big"
    big.mkdir()
    cams = json.loads((src / "cameras.json").read_text())
    views = {}
    for v in ("front", "left45", "front_stereo", "left45_stereo"):
        im = cv2.imread(str(src / f"{v}.jpg"))
        cv2.imwrite(str(big / f"{v}.jpg"), cv2.resize(im, (640, 640), interpolation=cv2.INTER_CUBIC),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        c = dict(cams["views"][v])
        c.update(fx=2 * c["fx"], fy=2 * c["fy"], cx=(c["cx"] + 0.5) * 2 - 0.5,
                 cy=(c["cy"] + 0.5) * 2 - 0.5, width=640, height=640)
        views[v] = c
    (big / "cameras.json").write_text(json.dumps({**cams, "views": views}))
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "mitsuface", "align", str(big), "--out", str(out),
                          "--max-size", "320"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "summary.json").read_text())["photos"] == str(out / "capture")
    for v in ("front", "left45"):
        info = json.loads((out / "poses" / f"{v}.info.json").read_text())
        assert info["image"] == str(out / "capture" / f"{v}.jpg")
        a = Camera.from_json((run / "poses" / f"{v}.json").read_text())
        b = Camera.from_json((out / "poses" / f"{v}.json").read_text())
        assert (b.width, b.height) == (320, 320) and np.allclose(a.K, b.K)
        deg, mm = pose_change(a, b)
        assert deg < 0.5 and mm < 5.0, (v, deg, mm)
    ev = evaluate_run(out, subj / "truth")["views"]
    assert ev["front"]["segmentation_iou"]["skin"] > 0.8


def test_a_profile_far_from_the_turned_front_pose_is_rejected():
    """implausible_profile: a right 90° landmark pose 8° from the front pose turned by −90°
    (the truth views of seeds 63–70 are up to 7.6° from it) is kept; one 45° from it (the wrong
    detections of seeds 68 and 70) is rejected with its angle; ±45° views are never judged."""
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.pipeline import PROFILE_PLAUSIBLE_DEG, implausible_profile
    front = Camera.orbit(2, 3, 0.55, fov_deg=30, width=256, height=256)

    def turned(yaw, pitch):
        c = yawed_camera(front, yaw)
        a = np.radians(pitch)
        Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        return Camera(c.K, c.width, c.height, c.R @ Rx, c.t)

    assert implausible_profile("right90", turned(-90, 8), front) is None
    deg = implausible_profile("right90", turned(-90, 45), front)
    assert deg is not None and abs(deg - 45) < 1e-6
    assert implausible_profile("right90", turned(-90 + PROFILE_PLAUSIBLE_DEG + 5, 0), front) is not None
    assert implausible_profile("right45", turned(-45, 45), front) is None
    assert implausible_profile("left90", turned(90, 45), None) is None


@pytest.fixture(scope="module")
def profile_run(template, tmp_path_factory):
    """A synthetic front + left 90° capture (seed 7, 192 px) and an align-like run folder for
    it: identity.json (the truth identity at a metric scale of 1.03) and the left profile's
    align-stage pose in poses_landmarks/ (the truth front turned by +90°, 6° too far)."""
    from mitsuface.align_rigid import yawed_camera
    from mitsuface.synth import synthesize
    root = tmp_path_factory.mktemp("profile")
    subj = synthesize(7, root / "subject", views=("front", "left90"), size=192, spp=4, progress=False)
    truth = {v: Camera.from_json(d["camera"])
             for v, d in json.loads((subj / "truth" / "views.json").read_text()).items()}
    w = json.loads((subj / "truth" / "weights.json").read_text())["identity"]
    run = root / "run"
    for sub in ("poses_landmarks", "segmentation"):
        (run / sub).mkdir(parents=True)
    (run / "identity.json").write_text(json.dumps({"identity": w, "scale": 1.03}))
    old = yawed_camera(truth["front"], 96.0)
    (run / "poses_landmarks" / "left90.json").write_text(old.to_json())
    return subj, run, truth, w


def test_profile_pose_turns_the_front_camera_and_scales_with_the_head(template, profile_run):
    """profile_pose starts from the front camera turned by the view's nominal yaw and aligns it
    to the photo's face silhouette: the result differs from that prior, and in the frame of a
    head s times larger (front camera t → s t, scale = s) it is the same pose with t → s t (to
    round-off), with the same photo segmentation."""
    from mitsuface.align_rigid import rotation_angle_deg, yawed_camera
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.pipeline import _segment_module, profile_pose
    subj, _, truth, w = profile_run
    seg = _segment_module()
    photo = load_rgb8(subj / "capture" / "left90.jpg")
    front = truth["front"]
    cam, ps = profile_pose(seg, template, w, photo, "left90", front)
    prior = yawed_camera(front, 90.0)
    assert ps.shape == photo.shape[:2] and set(np.unique(ps)) > {0}
    assert pose_change(cam, prior)[0] > 0.05
    s = 1.03
    big = Camera(front.K, front.width, front.height, front.R, front.t * s)
    cam_s, ps_s = profile_pose(seg, template, w, photo, "left90", big, scale=s)
    assert rotation_angle_deg(cam_s.R, cam.R) < 1e-4 and np.allclose(cam_s.t, s * cam.t, atol=1e-7)
    assert np.array_equal(ps_s, ps)
    none = profile_pose(seg, template, w, photo, "left90", front, segment=False)
    assert none[1] is None and rotation_angle_deg(none[0].R, cam.R) < 1e-4


def test_a_profile_placed_from_the_prior_is_placed_again_from_the_bundled_front(template, profile_run):
    """_replace_profiles (bundle_aligned, PROFILE_REPLACE): the align-stage pose is kept once in
    poses_prior/, the new pose (profile_pose from the given front, in the run's metric frame)
    goes to poses_landmarks/ with the photo segmentation at it, the returned angle is the old
    pose's gate angle (6°), and running it again (a resumed bundle) gives the same files."""
    from mitsuface.detect_landmarks import load_rgb8
    from mitsuface.pipeline import _replace_profiles, _segment_module, profile_pose
    import cv2
    subj, run, truth, w = profile_run
    seg = _segment_module()
    before = (run / "poses_landmarks" / "left90.json").read_text()
    front = Camera(truth["front"].K, 192, 192, truth["front"].R, truth["front"].t * 1.03)
    got = _replace_profiles(run, subj / "capture", template, ["left90"], front, seg)
    assert set(got) == {"left90"} and got["left90"] == pytest.approx(6.0, abs=1e-6)
    assert (run / "poses_prior" / "left90.json").read_text() == before
    want, ps = profile_pose(seg, template, w, load_rgb8(subj / "capture" / "left90.jpg"),
                            "left90", front, 1.03)
    new = Camera.from_json((run / "poses_landmarks" / "left90.json").read_text())
    assert pose_change(new, want)[0] < 1e-4 and pose_change(new, want)[1] < 1e-4
    seg_png = cv2.imread(str(run / "segmentation" / "left90_photo.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(seg_png, ps)
    files = {p: p.read_bytes() for p in run.rglob("*.json")} | {p: p.read_bytes() for p in run.rglob("*.png")}
    again = _replace_profiles(run, subj / "capture", template, ["left90"], front, seg)
    assert again == got
    assert {p: p.read_bytes() for p in files} == files
