"""Face segmentation (mitsuface.segment_face): synthetic truth, prior-only profile, astronaut, CLI, bad input."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from mitsuface.errors import InputError
from mitsuface.segment_face import SEG_CLASSES, colourise, segment_face, truth_to_seg
from mitsuface.types import REGION_NAMES

ARTIFACTS = Path(__file__).resolve().parents[1] / "runs" / "test-artifacts"
SEED = 3


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    from mitsuface.synth import synthesize
    out = tmp_path_factory.mktemp("seg") / "subject"
    synthesize(SEED, out, views=("front", "left45", "left90"), size=320, spp=8, progress=False)
    return out


def _load(capture, view):
    from mitsuface.detect_landmarks import load_rgb8
    img = load_rgb8(capture / "capture" / f"{view}.jpg")
    truth = truth_to_seg(cv2.imread(str(capture / "truth" / f"labels_{view}.png"), 0), REGION_NAMES)
    return img, truth


def test_truth_to_seg_mapping():
    lab = np.array([[0, 1, 2, 10, 11, 255, 5, 9]], np.uint8)
    assert truth_to_seg(lab, REGION_NAMES, merge_thin=False).tolist() == [[1, 0, 2, 1, 0, 0, 5, 9]]
    # a 1-px mouth interior is a closed mouth's lip line (merge_thin_mouth): no lips here → skin
    assert truth_to_seg(lab, REGION_NAMES).tolist() == [[1, 0, 2, 1, 0, 0, 1, 9]]


def test_front_view_against_truth(capture):
    from mitsuface.detect_landmarks import detect_landmarks
    img, truth = _load(capture, "front")
    seg = segment_face(img, detect_landmarks(img))
    assert seg.shape == truth.shape and seg.dtype == np.uint8 and seg.max() < len(SEG_CLASSES)
    assert _iou(seg > 0, truth > 0) > 0.9
    for c in (2, 3, 4):  # nose, upper lip, lower lip found where the truth has them
        assert _iou(seg == c, truth == c) > 0.5, SEG_CLASSES[c]


def test_iou_floors_front_and_45(capture):
    """Standalone path (landmarks, template projection) against the truth of one subject.

    Floors sit ~0.05 under the values measured when they were set (front: silhouette 0.949,
    brows 0.75/0.85, eyes 0.90/0.66, lips 0.69/0.61; left45: silhouette 0.976, nose 0.88,
    near brow/eye 0.62/0.91): a regression in the mesh labels, fusion, GrabCut or refinement
    fails them.
    """
    from mitsuface.detect_landmarks import detect_landmarks
    floors = {"front": {"silhouette": 0.90, 2: 0.88, 6: 0.70, 7: 0.80, 8: 0.85, 3: 0.64},
              "left45": {"silhouette": 0.92, 2: 0.83, 6: 0.57, 8: 0.86, 3: 0.70}}
    for view, fl in floors.items():
        img, truth = _load(capture, view)
        seg = segment_face(img, detect_landmarks(img))
        for c, lo in fl.items():
            got = _iou(seg > 0, truth > 0) if c == "silhouette" else _iou(seg == c, truth == c)
            assert got >= lo, (view, c if c == "silhouette" else SEG_CLASSES[c], round(got, 3))


def _template_prior(capture, view):
    from mitsuface.camera import Camera
    from mitsuface.render import raycast
    from mitsuface.template import load_template
    t = load_template("makehuman")
    cam = Camera.from_json(json.loads((capture / "truth" / "views.json").read_text())[view]["camera"])
    fid = raycast(t.mesh, cam)["face_id"]
    reg = np.full(fid.shape, 255, np.uint8)
    reg[fid >= 0] = t.region[fid[fid >= 0]]
    return truth_to_seg(reg, t.region_names)


def test_register_prior_recovers_offset_profile(capture):
    """A pose prior 12 % of the image off and 10 % too small (like the yawed front camera of
    the align stage) is moved back onto the head: registration gains ≥ 0.1 silhouette IoU."""
    from mitsuface.segment_face import register_prior
    img, truth = _load(capture, "left90")
    prior = _template_prior(capture, "left90")
    h, w = prior.shape
    c = np.array(np.nonzero(prior)).mean(axis=1)[::-1]
    M = np.array([[0.9, 0, 0.1 * c[0] + 0.12 * w], [0, 0.9, 0.1 * c[1] - 0.04 * h]])
    bad = cv2.warpAffine(prior, M, (w, h), flags=cv2.INTER_NEAREST)
    before = _iou(bad > 0, truth > 0)
    moved = register_prior(img, bad)
    assert moved.shape == bad.shape and moved.dtype == np.uint8
    assert _iou(moved > 0, truth > 0) >= before + 0.1
    seg = segment_face(img, None, bad)
    assert _iou(seg > 0, truth > 0) >= 0.85
    assert _iou(seg > 0, truth > 0) >= _iou(segment_face(img, None, bad, register=False) > 0,
                                            truth > 0) + 0.1


def test_prior_only_profile(capture):
    from mitsuface.camera import Camera
    from mitsuface.render import raycast
    from mitsuface.template import load_template
    img, truth = _load(capture, "left90")
    t = load_template("makehuman")
    cam = Camera.from_json(json.loads((capture / "truth" / "views.json").read_text())["left90"]["camera"])
    fid = raycast(t.mesh, cam)["face_id"]
    reg = np.full(fid.shape, 255, np.uint8)
    reg[fid >= 0] = t.region[fid[fid >= 0]]
    prior = truth_to_seg(reg, t.region_names)
    seg = segment_face(img, None, prior)
    assert seg.max() < len(SEG_CLASSES)
    assert _iou(seg > 0, truth > 0) > 0.85
    assert _iou(seg > 0, truth > 0) >= _iou(prior > 0, truth > 0) - 0.02  # not worse than the prior


def test_astronaut_plausible():
    skimage_data = pytest.importorskip("skimage.data")
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import save_png_srgb8
    img = np.ascontiguousarray(skimage_data.astronaut())
    seg = segment_face(img, detect_landmarks(img))
    counts = np.bincount(seg.ravel(), minlength=len(SEG_CLASSES))
    assert counts[1] == counts[1:].max() and counts[1] > 5000
    assert all(counts[c] > 0 for c in (2, 3, 4, 6, 7, 8, 9))
    rows = {c: np.nonzero(seg == c)[0].mean() for c in (2, 3, 8, 9)}
    cols = {c: np.nonzero(seg == c)[1].mean() for c in (8, 9)}
    assert rows[8] < rows[2] < rows[3] and rows[9] < rows[2]   # eyes above nose above lips
    assert cols[9] < cols[8]                                   # subject's right eye on image left
    out = save_png_srgb8(ARTIFACTS / "segment_astronaut.png", colourise(seg, img))
    assert cv2.imread(str(out)).shape == (512, 512, 3)


def test_bad_input():
    img = np.zeros((64, 64, 3), np.uint8)
    with pytest.raises(InputError, match="no landmarks"):
        segment_face(img, None, None)
    with pytest.raises(InputError, match="prior"):
        segment_face(img, None, np.zeros((32, 32), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        segment_face(img.astype(np.float32), None, None)
    with pytest.raises(InputError, match="RGB"):
        segment_face(np.zeros((4, 4, 5), np.uint8), None, None)


def test_cli(tmp_path, capture):
    def cli(*a):
        return subprocess.run([sys.executable, "-m", "mitsuface", "segment", *a],
                              capture_output=True, text=True)
    out = tmp_path / "seg.png"
    r = cli(str(capture / "capture" / "front.jpg"), "--out", str(out), "--colour")
    assert r.returncode == 0, r.stderr
    lab = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert lab.shape == (320, 320) and lab.max() < len(SEG_CLASSES)
    assert (tmp_path / "seg_colour.png").is_file()
    (tmp_path / "empty.jpg").write_bytes(b"")
    for bad in ([str(tmp_path / "missing.jpg"), "--out", str(out)],
                [str(tmp_path / "empty.jpg"), "--out", str(out)],
                [str(capture / "capture" / "front.jpg"), "--out", str(out), "--prior",
                 str(tmp_path / "nope.png")]):
        r = cli(*bad)
        assert r.returncode == 2 and r.stderr.startswith("mitsuface: error:") and \
            len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_mirror_table_and_mirror_landmarks(capture):
    """The mirror permutation pairs left/right landmarks (eye corners, mouth corners, irises) and
    is an involution; landmarks from the mirrored front photo, mapped back, land on the direct ones."""
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.segment_face import _mirror_table, mirror_check_landmarks, mirror_landmarks
    mir = _mirror_table()
    assert mir.shape == (478,) and sorted(mir.tolist()) == list(range(478))
    assert (mir[mir] == np.arange(478)).all()
    for a, b in ((33, 263), (61, 291), (468, 473), (234, 454)):
        assert mir[a] == b and mir[b] == a
    assert mir[1] == 1 and mir[152] == 152           # nose tip, chin on the midline
    img, _ = _load(capture, "front")
    lm, m = detect_landmarks(img), mirror_landmarks(img)
    err = np.linalg.norm(lm.xy[:478] - m.xy, axis=1)
    assert np.median(err) < 3.0, np.median(err)       # px at 320²; a wrong permutation is ≥ 10
    assert mirror_check_landmarks(img, lm) is None     # frontal: no larger turn to find


def test_align_lips_moves_onto_mouth_line():
    """Lips drawn 6 px above a dark mouth line on a flat skin patch are moved onto it."""
    from mitsuface.segment_face import align_lips
    h = w = 200
    img = np.full((h, w, 3), (200, 150, 120), np.uint8)
    img[118:120, 60:140] = (90, 50, 40)               # mouth line, rows 118-119
    seg = np.ones((h, w), np.uint8)
    seg[100:113, 60:140] = 3                           # upper lip, split at row 113 (6 px high)
    seg[113:126, 60:140] = 4
    out = align_lips(img, seg)
    ys3, ys4 = np.nonzero(out == 3)[0], np.nonzero(out == 4)[0]
    assert abs((ys3.max() + ys4.min()) / 2 - 118.5) <= 1, (ys3.max(), ys4.min())   # was 6 px off
    assert (out == 3).sum() == (seg == 3).sum() and (out == 4).sum() == (seg == 4).sum()
    assert set(np.unique(out)) == {1, 3, 4}


def test_brows_moved_together_onto_dark_hair():
    """Two brows drawn 4 px too low and 3 px too far right on a flat skin patch are moved onto
    the dark brow hair by one common shift; the far-side brow, without contrast of its own
    here, is moved with the clear one (alone it would stay where it is)."""
    from mitsuface.segment_face import refine_features
    h = w = 240
    img = np.full((h, w, 3), (200, 150, 120), np.uint8)
    img[80:88, 50:100] = (70, 45, 35)                  # clear brow (subject's right)
    seg = np.zeros((h, w), np.uint8)
    seg[30:220, 30:210] = 1
    seg[84:92, 53:103] = 7
    seg[84:92, 153:178] = 6
    alone = refine_features(img, seg, grabcut_classes=(), joint_brows=False)
    assert ((alone == 6) == (seg == 6)).all()
    out = refine_features(img, seg, grabcut_classes=())
    for c, (y0, x0, x1) in {7: (80, 50, 100), 6: (80, 150, 175)}.items():
        ys, xs = np.nonzero(out == c)
        assert (ys.min(), xs.min(), xs.max() + 1) == (y0, x0, x1), (c, ys.min(), xs.min())
    assert ((out == 6) | (out == 7)).sum() == ((seg == 6) | (seg == 7)).sum()
    left = (np.isin(seg, (6, 7))) & ~np.isin(out, (6, 7))
    assert (out[left] == 1).all()                      # pixels the brows leave become skin


def test_prior_path_bands_front_and_back():
    """_head_front: head pixels in front of a profile prior (its nose side), within its rows;
    _behind_prior: the dilated prior behind the nose column and above the nose's lowest row."""
    from mitsuface.segment_face import _behind_prior, _head_front
    prior = np.zeros((100, 100), np.uint8)
    prior[20:80, 30:60] = 1
    prior[40:50, 55:60] = 2                            # nose on the image right: facing +x
    head = np.zeros((100, 100), bool)
    head[10:90, 20:75] = True
    front = _head_front(prior, head)
    assert front[20:80, 60:75].all() and not front[:20].any() and not front[80:].any()
    assert not front[:, :60].any()
    back = _behind_prior(prior, 8)
    assert back[25:49, 22:30].all()                    # behind, above the nose's lowest row (49)
    assert not back[50:].any() and not back[:, 58:].any()
    assert not _head_front(np.where(prior == 2, 1, prior).astype(np.uint8), head).any()  # no nose


def test_below_prior_is_the_neck_side():
    """_below_prior: the pixels beneath a profile prior (within 45° of straight down from the
    nearest prior pixel) and below its lowest lip row — not in front of it, behind it, or under
    the nose or lips."""
    from mitsuface.segment_face import _below_prior
    prior = np.zeros((100, 100), np.uint8)
    prior[20:80, 30:60] = 1
    prior[40:50, 55:60] = 2                            # nose, facing +x
    prior[55:58, 52:60] = 3
    prior[58:61, 52:60] = 4                            # lips: lowest row 60
    below = _below_prior(prior)
    assert below[80:100, 30:60].all()                  # under the jaw / chin
    assert below[95, 20] and below[95, 69]             # farther down, widening at 45°
    assert not below[:61].any()                        # not beside the face or under nose/lips
    assert not below[62:80, 60:].any() and not below[62:80, :30].any()
    assert not below[85, 20] and not below[85, 69]     # behind / in front more than below
    assert not below[prior > 0].any()
    assert not _below_prior(np.where(prior > 1, 1, prior).astype(np.uint8)).any()  # no mouth, no nose


def test_closed_mouth_at_1024_has_no_inner_mouth():
    """Subject 1 (closed mouth) frontal at 1024², as benchmarks/surrogate.py segments it
    (ambient render, 16 spp, prior = the template ray-cast): no ``inner_mouth`` and the lips
    where the truth has them. MediaPipe on the full 1024² photo opens the inner lip contour
    (7.6 px: a 238-px false mouth, lips 0.39/0.35 IoU); with the landmarks detected at
    LANDMARK_FACE_PX and the thin opening merged before the fusion: 0.74/0.81 (0.70/0.79 for
    the same subject at 512²)."""
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.project_photons import render_segmentation
    from mitsuface.render import render
    from mitsuface.segment_face import LANDMARK_FACE_PX, landmark_face_px
    from mitsuface.synth import label_map, make_subject, view_camera
    from mitsuface.template import load_template
    t = load_template("makehuman")
    s = make_subject(t, 1, albedo_size=1024)
    _, cam = view_camera("front", 1, 1024)
    photo = linear_to_srgb8(render(s.mesh, s.albedo, cam, "ambient", spp=16))
    truth = truth_to_seg(label_map(t, s.mesh, cam), t.region_names)
    assert not (truth == 5).any()
    lm = detect_landmarks(photo)
    assert landmark_face_px(lm) > 1.4 * LANDMARK_FACE_PX     # the reduction is exercised
    seg = segment_face(photo, lm, render_segmentation(t, t.mesh, cam))
    assert (seg == 5).sum() == 0
    for c in (3, 4):
        assert _iou(seg == c, truth == c) > 0.65, (SEG_CLASSES[c], _iou(seg == c, truth == c))


def test_align_lips_moves_open_mouth_onto_opening():
    """An open mouth (8-px dark opening) drawn 6 px too high is moved onto the photo's opening:
    the dark-line detector spans the opening (LIPS_RIDGE_SPAN); a 2-px one sees no contrast
    inside the uniform opening and is drawn to its edges."""
    from mitsuface import segment_face as sf
    h = w = 200
    img = np.full((h, w, 3), (200, 150, 120), np.uint8)
    img[112:126, 60:140] = (180, 110, 100)             # lips (lighter than the opening)
    img[115:123, 60:140] = (60, 30, 30)                # opening, rows 115-122
    seg = np.ones((h, w), np.uint8)
    seg[100:109, 60:140] = 3
    seg[109:117, 60:140] = 5                           # drawn 6 px too high
    seg[117:126, 60:140] = 4
    out = sf.align_lips(img, seg)
    ys5 = np.nonzero(out == 5)[0]
    assert abs((ys5.min() + ys5.max()) / 2 - 118.5) <= 1, (ys5.min(), ys5.max())   # was 6 px off
    assert (out == 5).sum() == (seg == 5).sum()


def test_far_brow_scored_inside_face_moves_onto_outline():
    """A far-side brow (16 px wide) drawn 12 px inward of its hair (8 px, ending on the face
    outline) is moved onto the hair and partly over the outline (the part outside dropped):
    its score counts only the pixels inside the face (BROW_SCORE_INSIDE). Counting the
    dropped pixels as d = 0 held it at the outline with 8 skin pixels (x 184-199)."""
    from mitsuface.segment_face import _refine_brows_joint
    h = w = 240
    img = np.full((h, w, 3), (200, 150, 120), np.uint8)
    img[:, 200:] = (120, 160, 200)                     # background beyond the outline (x = 200)
    img[80:88, 192:200] = (70, 45, 35)                 # brow hair, x 192-199
    seg = np.zeros((h, w), np.uint8)
    seg[30:220, 30:200] = 1
    seg[80:88, 180:196] = 6
    lab = cv2.cvtColor(cv2.GaussianBlur(img, (0, 0), 1.0), cv2.COLOR_RGB2LAB).astype(np.float32)
    out = _refine_brows_joint(lab, seg)
    ys, xs = np.nonzero(out == 6)
    assert xs.max() == 199 and xs.min() >= 187, (xs.min(), xs.max())
    assert (ys.min(), ys.max()) == (80, 87)
    assert (out[seg == 6] != 6).sum() > 0 and (out[(seg == 6) & (out != 6)] == 1).all()


def test_readd_far_brow_next_to_dark_face_strip():
    """The far brow's outer end cut by GrabCut together with the face's dark outer strip is put
    back: its colour is judged against the background outside both face estimates
    (READD_RING_OUTSIDE), not against that strip (as dark as brow hair: nothing came back)."""
    from mitsuface.segment_face import _readd_features
    h = w = 200
    img = np.full((h, w, 3), (120, 160, 200), np.uint8)
    img[30:170, 30:170] = (200, 150, 120)
    img[30:170, 170:175] = (80, 55, 45)                # the face's dark outer strip, cut off
    img[80:88, 160:175] = (60, 40, 30)                 # far brow hair running onto it
    fg = np.zeros((h, w), bool)
    fg[30:170, 30:170] = True
    labels = np.zeros((h, w), np.uint8)
    labels[30:170, 30:175] = 1
    labels[80:88, 150:175] = 7
    out = _readd_features(img, fg, labels, float(np.sqrt(fg.sum())))
    assert out[80:88, 170:174].all()                   # the brow within the re-add band
    assert not (out & (labels == 0)).any() and (out & fg).sum() == fg.sum()
