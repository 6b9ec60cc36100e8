"""MediaPipe FaceLandmarker (mitsuface.detect_landmarks), its install, the CLI and the template correspondence."""
import importlib.metadata as md
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mitsuface.detect_landmarks import (IRIS_CENTER_LEFT, IRIS_CENTER_RIGHT, MOUTH_CORNER_LEFT,
                                        MOUTH_CORNER_RIGHT, N_LANDMARKS, NOSE_TIP, detect_landmarks,
                                        draw_landmarks, template_landmark_points)
from mitsuface.errors import InputError

ARTIFACTS = Path(__file__).resolve().parents[1] / "runs" / "test-artifacts"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "mitsuface", *args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def astronaut():
    skimage_data = pytest.importorskip("skimage.data")
    return np.ascontiguousarray(skimage_data.astronaut())


def test_single_opencv():
    names = sorted({(d.metadata["Name"] or "").lower().replace("_", "-") for d in md.distributions()})
    opencv = [n for n in names if n.startswith("opencv")]
    assert opencv == ["opencv-contrib-python-headless"], opencv
    assert "mediapipe" in names
    import mediapipe  # noqa: F401  (imports cv2 itself: must be the headless contrib build)
    assert hasattr(cv2, "xfeatures2d") or hasattr(cv2, "ximgproc")  # the contrib modules


def test_astronaut_gets_478_landmarks_and_an_overlay(astronaut):
    lm = detect_landmarks(astronaut)
    assert lm is not None and lm.xy.shape == (N_LANDMARKS, 2) and lm.z.shape == (N_LANDMARKS,)
    assert (lm.width, lm.height) == (512, 512)
    # The face is in the upper middle; subject's right (468, 61) is on the image left.
    assert 150 < lm.xy[NOSE_TIP, 0] < 300 and 60 < lm.xy[NOSE_TIP, 1] < 200
    assert lm.xy[IRIS_CENTER_RIGHT, 0] < lm.xy[IRIS_CENTER_LEFT, 0]
    assert lm.xy[MOUTH_CORNER_RIGHT, 0] < lm.xy[MOUTH_CORNER_LEFT, 0]
    from mitsuface.imageio import save_png_srgb8
    out = save_png_srgb8(ARTIFACTS / "landmarks_astronaut.png", draw_landmarks(astronaut, lm))
    assert cv2.imread(str(out)).shape == (512, 512, 3)


def test_grey_and_exif_rotated_inputs(astronaut, tmp_path):
    ref = detect_landmarks(astronaut)
    grey = cv2.cvtColor(astronaut, cv2.COLOR_RGB2GRAY)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)
    for img in (grey, tmp_path / "grey.png"):
        lm = detect_landmarks(img)
        assert lm is not None and np.median(np.linalg.norm(lm.xy - ref.xy, axis=1)) < 3.0
    # Pixels stored rotated 90° counter-clockwise + EXIF orientation 6 ("rotate 90° CW to view").
    from PIL import Image
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.rot90(astronaut[:, :448], 1)).save(tmp_path / "rot.jpg", quality=95, exif=exif)
    lm = detect_landmarks(tmp_path / "rot.jpg")
    assert lm is not None and (lm.width, lm.height) == (448, 512)
    assert np.median(np.linalg.norm(lm.xy - ref.xy, axis=1)) < 3.0


def test_bad_input_names_the_file(tmp_path):
    bad = tmp_path / "corrupt.jpg"
    bad.write_bytes(b"\xff\xd8\xff not really a jpeg")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    for path in (bad, empty, tmp_path / "missing.jpg"):
        with pytest.raises(InputError, match=path.name):
            detect_landmarks(path)
    with pytest.raises(InputError, match="float32"):
        detect_landmarks(np.zeros((64, 64, 3), np.float32))
    with pytest.raises(InputError, match="shape"):
        detect_landmarks(np.zeros((64, 64, 2), np.uint8))
    with pytest.raises(InputError, match="corrupt.jpg"):
        detect_landmarks(np.zeros((64, 64, 3), np.uint8), model=bad)
    r = _cli("landmarks", str(bad))
    assert r.returncode == 2 and "corrupt.jpg" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_cli_json_overlay_and_no_face(astronaut, tmp_path):
    photo = tmp_path / "astronaut.jpg"
    cv2.imwrite(str(photo), astronaut[..., ::-1])
    r = _cli("landmarks", str(photo), "--json", "--overlay", str(tmp_path / "o.png"))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert len(d["xy"]) == N_LANDMARKS and d["width"] == 512 and (tmp_path / "o.png").is_file()
    blank = tmp_path / "wall.png"
    cv2.imwrite(str(blank), np.full((128, 128, 3), 120, np.uint8))
    r = _cli("landmarks", str(blank))
    assert r.returncode == 2 and "wall.png" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# ----------------------------------------------------------------- synthetic captures
SEEDS = (1, 2, 3)
#: MediaPipe index ↔ truth anatomical landmark, with a tolerance in px at 512² (up to ≈ 10 px
#: seen for mouth corners on seed 3; the two
#: definitions differ: MediaPipe 1 lies ≈ 5-8 px below the template's most forward nose
#: vertex, its iris centres ≈ 7 px lateral of the eyeball's most forward vertex).
PAIRS = {"nose_tip": (NOSE_TIP, 12.0), "mouth_corner_right": (MOUTH_CORNER_RIGHT, 12.0),
         "mouth_corner_left": (MOUTH_CORNER_LEFT, 12.0), "pupil_right": (IRIS_CENTER_RIGHT, 12.0),
         "pupil_left": (IRIS_CENTER_LEFT, 12.0)}
#: Which pairs are in view: everything in front; the near side at 45°.
IN_VIEW = {"front": tuple(PAIRS), "left45": ("nose_tip", "mouth_corner_left", "pupil_left"),
           "right45": ("nose_tip", "mouth_corner_right", "pupil_right")}


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    from mitsuface.synth import synthesize
    root = tmp_path_factory.mktemp("lm_syn")
    return [synthesize(s, root / f"seed{s}", size=512, spp=16, views=tuple(IN_VIEW), progress=False)
            for s in SEEDS]


def test_synthetic_photos_detected_near_truth_landmarks(captures):
    errors = []
    for cap in captures:
        truth = json.loads((cap / "truth" / "landmarks.json").read_text())
        for view, names in IN_VIEW.items():
            lm = detect_landmarks(cap / "capture" / f"{view}.jpg")
            assert lm is not None, f"no face in {cap.name}/{view}"
            for name in names:
                idx, tol = PAIRS[name]
                xy = np.array(truth["views"][view]["xy"][truth["names"].index(name)])
                e = float(np.linalg.norm(lm.xy[idx] - xy))
                assert e < tol, f"{cap.name}/{view} {name}: {e:.1f} px from the truth"
                errors.append(e)
    assert np.median(errors) < 6.0


# ----------------------------------------------------------------- template correspondence
def test_template_points_reproject_onto_fresh_detections():
    """§4.1 correspondence: stored surface points vs detections in new renders (yaw 0, ±20°)."""
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.pipeline import default_lighting, orbit_camera
    from mitsuface.render import render
    from mitsuface.template import load_template
    t = load_template("makehuman")
    idx, pts = template_landmark_points(t)
    assert len(idx) >= 100 and {MOUTH_CORNER_LEFT, IRIS_CENTER_LEFT, IRIS_CENTER_RIGHT} <= set(idx.tolist())
    for yaw in (0.0, 20.0, -20.0):
        cam = orbit_camera(yaw, 0.0, 512)
        img = render(t.mesh, t.albedo, cam, default_lighting("sh"), spp=16, seed=1)
        lm = detect_landmarks(linear_to_srgb8(img))
        assert lm is not None
        err = np.linalg.norm(cam.project(pts) - lm.xy[idx], axis=1)
        assert np.median(err) < 2.0, f"yaw {yaw}: median {np.median(err):.2f} px"
    # Deformed vertices move the points with the surface.
    _, moved = template_landmark_points(t, t.mesh.vertices + np.float32([0, 0.01, 0]))
    assert np.allclose(moved - pts, [0, 0.01, 0], atol=1e-6)


# ----------------------------------------------------------------- face-size normalisation
def test_large_face_detected_at_landmark_face_px():
    """A 1024² synthetic frontal photo (subject 1, closed mouth, ambient, 16 spp): the face
    (√ oval area ≈ 500 px) is larger than LANDMARK_FACE_PX, so detect_landmarks detects on the
    photo reduced to that face size. The inner-lip gap 13–14 in face units (÷ √ oval area) is
    then that of the 512² photo (measured 0.0083 vs 0.0099); detected on the full 1024² photo
    MediaPipe opens the inner lip contour (0.0155)."""
    from mitsuface.detect_landmarks import LANDMARK_FACE_PX, landmark_face_px
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.render import render
    from mitsuface.synth import make_subject, view_camera
    from mitsuface.template import load_template
    t = load_template("makehuman")
    s = make_subject(t, 1, albedo_size=1024)

    def gap(lm):
        return float(np.linalg.norm(lm.xy[13] - lm.xy[14])) / landmark_face_px(lm)
    photos = {}
    for size in (512, 1024):
        _, cam = view_camera("front", 1, size)
        photos[size] = linear_to_srgb8(render(s.mesh, s.albedo, cam, "ambient", spp=16))
    lm512, lm1024 = detect_landmarks(photos[512]), detect_landmarks(photos[1024])
    full = detect_landmarks(photos[1024], max_face_px=None)
    assert landmark_face_px(lm512) < LANDMARK_FACE_PX < landmark_face_px(full) / 1.4
    assert (lm1024.width, lm1024.height) == (1024, 1024)
    # same face: the reduced detection mapped back lies on the full-size one (≈ 2 px at 1024²)
    assert np.median(np.linalg.norm(lm1024.xy - full.xy, axis=1)) < 3.0
    g512, g1024, gfull = gap(lm512), gap(lm1024), gap(full)
    assert abs(g1024 / g512 - 1) < 0.25, (g512, g1024)
    assert gfull > 1.4 * g512, (g512, gfull)             # what the reduction avoids
    # at or below LANDMARK_FACE_PX the photo is detected as it is
    assert np.array_equal(lm512.xy, detect_landmarks(photos[512], max_face_px=None).xy)
