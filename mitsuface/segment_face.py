"""Face segmentation of photos and renders into the classes of §4.2 (L_seg), one function for both.

Classes (:data:`SEG_CLASSES`, index = label): 0 background (hair and body merged into it, as
§4.2 does), 1 skin, 2 nose, 3 upper_lip, 4 lower_lip, 5 inner_mouth, 6 brow_left, 7 brow_right,
8 eye_left, 9 eye_right ("left" = the subject's left, image right in a frontal photo).

**Face silhouette** = every label ≥ 1 = the template regions skin, nose, lips, mouth interior,
brows, eyes and **ears** (ears are skin-coloured and lie on the face outline in side views, so a
photo segmentation can see them; they are labelled skin). The scalp (hair) and the neck (body) are
background: :func:`truth_to_seg` maps template region ids to these classes.

Method (:func:`segment_face`), the same for photos and renders so that the two are commensurate:

1. **Inner regions from the landmark mesh, labelled by the template.** MediaPipe's 852-triangle
   face tessellation (``FaceLandmarksConnections.FACE_LANDMARKS_TESSELATION``) is drawn with the
   detected 2-D landmarks. Each triangle is split into ``ATLAS_SUBDIV²`` sub-triangles whose label
   is the template region under their centre (the 3-D landmark points of the template
   correspondence, :func:`mitsuface.detect_landmarks.template_landmark_points`, interpolated and
   snapped to the nearest template vertex). The region boundaries in a photo are therefore the
   template's boundaries carried by the landmarks, exactly what the aligned template's render
   gives. The eye openings and the mouth opening (holes of the tessellation) are filled from the
   eyelid contours (eye) and the inner lip contour (inner mouth; an opening thinner than
   :func:`merge_thin_mouth` allows is a closed mouth's lip line and goes to the lips). The
   landmarks of a face larger than :data:`LANDMARK_FACE_PX` are detected on the photo reduced
   to that size (MediaPipe's inner lip contour opens on large faces;
   :func:`mitsuface.detect_landmarks.detect_landmarks` does this itself, landmarks from
   elsewhere are re-detected). Occlusion (45° views): painter's
   order by MediaPipe's relative depth ``z``, far triangles first.
2. **Template projection** (:func:`template_projection`): the neutral template posed by PnP on
   the template landmark points (focal length: best of :data:`PNP_FOCALS`) and ray-cast. It has
   what the 2-D mesh lacks: ears, hairline, the skin/neck boundary, and true 3-D occlusion of
   the far-side brow and eye at 45°. The inner classes are a blur-weighted vote of the mesh
   labels and the projection (:func:`_fuse_labels`; the mouth opening from the lips' contour).
   When a ``prior`` is given it replaces the projection.
3. **Silhouette by GrabCut** (OpenCV, colour GMMs, deterministic seed) seeded by mesh ∪
   projection: sure foreground = the eroded mesh skin and eroded projection, probable
   foreground = a band around them, sure background = outside the dilated band and the
   projection's (eroded) neck. GrabCut stops at hair and background by colour; the neck
   (face-coloured) is cut by the template's neck. The mesh is *not* forced into the result: on
   the far side of a turned face MediaPipe's contour overshoots onto the background. Feature
   pixels just outside the cut that are unlike every nearby background colour are put back
   (:func:`_readd_features`: a dark far-side eye or brow on the outline).
4. **Prior path** (``landmarks is None``, e.g. full profiles where the landmarker fails; also
   when a prior is given and the landmarks imply |yaw| > :data:`PROFILE_YAW_DEG`): the
   ``prior`` label map (the align stage's fitted head rendered from the view's pose prior) is
   first moved onto the photo (:func:`register_prior`: chamfer match of its contour against the
   outline of a GrabCut head mask, shift/scale/aspect; the profile pose prior is 20–80 px off),
   then seeds GrabCut (eroded prior = sure fg, dilated-prior band — wider behind the face
   above the nose, :func:`_behind_prior` — and the head in front of the prior, towards its
   nose (:func:`_head_front`) = probable, rest = sure bg); the result
   is clipped to that (no neck growth) and the prior's inner regions
   are kept inside the new silhouette. When both landmarks and a prior are given, the landmark
   path is used with the prior in place of the template projection (weight
   :data:`PRIOR_FUSE_WEIGHT` in the fusion).
5. **Feature refinement** (:func:`refine_features`): the two brows are shifted rigidly by one
   common shift (a few px) onto the photo's darker brow hair (:func:`_refine_brows_joint`: the
   pose error is common to both, the far-side brow of a turned face is too foreshortened to be
   placed alone); each eye region is shifted rigidly onto the local contrast against skin,
   then re-cut by a local GrabCut (sclera/iris against skin); the lips are shifted vertically
   onto the photo's mouth line, a thin dark line (:func:`align_lips`).
0. **Mirror check** (before all of this, when landmarks are given,
   :func:`mirror_check_landmarks`): MediaPipe also runs on the mirrored photo; when its
   landmarks, mapped back, imply a clearly larger head turn on the same side, they replace the
   given ones and the prior (fitted to the given ones) is dropped for the template projection.

Measured by ``benchmarks/segmentation.py`` (IoU per class vs truth, 0/±45/±90°).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from mitsuface.errors import InputError

SEG_CLASSES = ("background", "skin", "nose", "upper_lip", "lower_lip", "inner_mouth",
               "brow_left", "brow_right", "eye_left", "eye_right")
#: Template region name → SEG label (anything else, e.g. scalp, neck: background).
REGION_TO_SEG = {"skin": 1, "ears": 1, "nose": 2, "upper_lip": 3, "lower_lip": 4,
                 "mouth_interior": 5, "brow_left": 6, "brow_right": 7, "eye_left": 8,
                 "eye_right": 9}
#: (R, G, B) per class for visualisations.
SEG_COLOURS = np.array([(0, 0, 0), (225, 180, 150), (255, 140, 0), (220, 40, 80), (150, 20, 60),
                        (60, 0, 30), (40, 200, 40), (20, 120, 255), (0, 255, 255),
                        (255, 0, 255)], np.uint8)
ATLAS_SUBDIV = 4
#: Ordered MediaPipe contours (subject's left = MediaPipe "left").
EYE_LEFT = (263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388, 466)
EYE_RIGHT = (33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246)
LIPS_INNER = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 415, 310, 311, 312, 13, 82, 81,
              80, 191)
from mitsuface.detect_landmarks import (FACE_OVAL, LANDMARK_FACE_PX,  # noqa: E402,F401  (shared)
                                        detect_at_face_size, landmark_face_px)


#: An ``inner_mouth`` region thinner than ``max(MOUTH_MIN_PX, ⌊MOUTH_MIN_FRAC · √(face pixels)⌋)``
#: pixels is not a visible mouth interior but the lip line of a closed mouth: it belongs to the
#: lips. √(face area) is 250–320 px for a head filling a 512² photo: 3 px there, 5–7 px at 1024².
MOUTH_MIN_PX = 3
MOUTH_MIN_FRAC = 0.011


def merge_thin_mouth(seg: np.ndarray, min_px: int | None = None) -> np.ndarray:
    """(H, W) uint8 SEG labels with the parts of ``inner_mouth`` thinner than ``min_px`` relabelled.

    Part of the class definition, applied to every label map (photo and render segmentations,
    truth maps through :func:`truth_to_seg`): a mouth opening is ``inner_mouth`` only where it
    survives a morphological opening with a ``min_px``-square kernel (rounded up to odd;
    default: scaled with the face, see :data:`MOUTH_MIN_FRAC`). Thinner pixels (the closed mouth's lip line: 1–2 px at
    512², 2–3 px at 1024², below what a segmentation or a ±0.5 px flow resolves) go to the nearer
    of upper and lower lip (skin if the map has neither), so the lip line stays the boundary
    between the two lips. An open mouth (thick interior) is unchanged.
    """
    import cv2
    seg = np.asarray(seg, np.uint8)
    m = seg == 5
    if not m.any():
        return seg
    if min_px is None:
        min_px = max(MOUTH_MIN_PX, int(MOUTH_MIN_FRAC * np.sqrt(float((seg > 0).sum()))))
    side = min_px | 1            # odd: OpenCV's opening with an even kernel shifts the region
    k = np.ones((side, side), np.uint8)
    thin = m & ~cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_OPEN, k,
                                 borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
    if not thin.any():
        return seg
    out = seg.copy()
    dist = [cv2.distanceTransform((seg != c).astype(np.uint8), cv2.DIST_L2, 3)
            if (seg == c).any() else None for c in (3, 4)]
    if dist[0] is None and dist[1] is None:
        out[thin] = 1
    elif dist[1] is None:
        out[thin] = 3
    elif dist[0] is None:
        out[thin] = 4
    else:
        out[thin] = np.where(dist[0][thin] <= dist[1][thin], 3, 4)
    return out


def truth_to_seg(label_map: np.ndarray, region_names, merge_thin: bool = True) -> np.ndarray:
    """Template region ids (H, W) uint8 (255 = background) → (H, W) uint8 SEG labels.

    merge_thin: apply :func:`merge_thin_mouth` (the class definition; off only for the atlas,
    which samples labels at points, not regions).
    """
    lut = np.zeros(256, np.uint8)
    for i, name in enumerate(region_names):
        lut[i] = REGION_TO_SEG.get(name, 0)
    out = lut[np.asarray(label_map, np.uint8)]
    return merge_thin_mouth(out) if merge_thin else out


def colourise(seg: np.ndarray, image_rgb8: np.ndarray | None = None, alpha: float = 0.55):
    """(H, W, 3) uint8 colour picture of ``seg``, blended over ``image_rgb8`` if given."""
    col = SEG_COLOURS[np.clip(seg, 0, len(SEG_CLASSES) - 1)]
    if image_rgb8 is None:
        return col
    img = image_rgb8.astype(np.float32)
    out = np.where(seg[..., None] > 0, (1 - alpha) * img + alpha * col, img)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ template-labelled atlas
ATLAS_YAWS = (0.0, 35.0, -35.0)


def _tessellation() -> np.ndarray:
    """(852, 3) int64 MediaPipe face-mesh triangles (landmark ids)."""
    from mediapipe.tasks.python.vision import FaceLandmarksConnections as C
    e = [(c.start, c.end) for c in C.FACE_LANDMARKS_TESSELATION]
    return np.array([(e[i][0], e[i + 1][0], e[i + 2][0]) for i in range(0, len(e), 3)], np.int64)


def _sub_barycentrics(n: int) -> np.ndarray:
    """(n², 3, 3) corner barycentrics of the sub-triangles of a regular grid on a triangle."""
    subs = []
    for i in range(n):
        for j in range(n - i):
            subs.append(((i, j), (i + 1, j), (i, j + 1)))
            if i + j < n - 1:
                subs.append(((i + 1, j), (i + 1, j + 1), (i, j + 1)))
    return np.array([[(u / n, v / n, 1 - (u + v) / n) for u, v in sub] for sub in subs])


def build_atlas(template, size: int = 768) -> np.ndarray:
    """(852, ATLAS_SUBDIV²) uint8 SEG label of each tessellation sub-triangle, from the template.

    The neutral template is rendered (ambient light) at yaw 0 and ±35°; MediaPipe landmarks are
    detected on each render; a sub-triangle's label is the template region ray-cast at its
    centre in the view where its triangle is largest (most frontal). Run once per template
    (``tools/make_segment_atlas.py``); the result ships in ``mitsuface/data``.
    """
    from mitsuface.camera import Camera
    from mitsuface.detect_landmarks import detect_landmarks
    from mitsuface.imageio import linear_to_srgb8
    from mitsuface.render import raycast, render
    tri, bary = _tessellation(), _sub_barycentrics(ATLAS_SUBDIV)
    best_area = np.full(len(tri), -1.0)
    labels = np.zeros((len(tri), len(bary)), np.uint8)
    for yaw in ATLAS_YAWS:
        cam = Camera.orbit(yaw, 0.0, 0.55, target=(0.0, 0.0, 0.03), width=size, height=size)
        img = linear_to_srgb8(render(template.mesh, template.albedo, cam, "ambient", spp=16))
        lm = detect_landmarks(img, max_face_px=None)   # full size, as the shipped atlas was built
        if lm is None:
            raise RuntimeError(f"build_atlas(): no landmarks on the template render at yaw {yaw}")
        fid = raycast(template.mesh, cam)["face_id"]
        reg = np.full(fid.shape, 255, np.uint8)
        reg[fid >= 0] = template.region[fid[fid >= 0]]
        seg = truth_to_seg(reg, template.region_names, merge_thin=False)
        c = lm.xy[tri]                                            # (T, 3, 2)
        d1, d2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
        area = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / 2
        centre = np.einsum("sk,tkd->tsd", bary.mean(axis=1), c)   # (T, S, 2)
        uv = np.clip(np.round(centre).astype(int), 0, size - 1)
        better = area > best_area
        labels[better] = seg[uv[better, :, 1], uv[better, :, 0]]
        best_area[better] = area[better]
    return labels


def atlas_path(template_name: str):
    from pathlib import Path
    return Path(__file__).parent / "data" / f"segment_atlas_{template_name}_mediapipe.npy"


@lru_cache(maxsize=2)
def _atlas(template_name: str = "makehuman"):
    """``(tri (T, 3) landmark ids, bary (S, 3, 3), labels (T, S) uint8)`` (built if missing)."""
    path = atlas_path(template_name)
    if path.is_file():
        labels = np.load(path)
    else:
        from mitsuface.template import load_template
        labels = build_atlas(load_template(template_name))
        np.save(path, labels)
    return _tessellation(), _sub_barycentrics(ATLAS_SUBDIV), labels


#: Focal lengths tried for the landmark PnP when the camera is unknown, × the image's long side
#: (phone main camera ≈ 0.8 to telephoto portrait ≈ 3); the one with the least reprojection error wins.
PNP_FOCALS = (0.8, 1.2, 1.8, 2.6, 3.6)


@lru_cache(maxsize=1)
def _template_data(template_name: str = "makehuman"):
    from mitsuface.detect_landmarks import template_landmark_points
    from mitsuface.template import load_template
    t = load_template(template_name)
    idx, X = template_landmark_points(t)
    lut = np.zeros(256, np.uint8)
    for i, name in enumerate(t.region_names):
        lut[i] = REGION_TO_SEG.get(name, 0)
    neck = t.region_names.index("neck") if "neck" in t.region_names else -1
    return t, idx, X, lut, neck


def _landmark_pnp(shape, lm, template_name: str = "makehuman"):
    """``(K, R, t)`` of the neutral template posed by PnP on the landmarks (None if it fails).

    The focal length is the best of :data:`PNP_FOCALS` by mean reprojection error.
    """
    import cv2
    t, idx, X, lut, neck = _template_data(template_name)
    h, w = shape
    x = np.ascontiguousarray(lm.xy[idx], np.float64).reshape(-1, 1, 2)
    Xc = np.ascontiguousarray(X, np.float64).reshape(-1, 1, 3)
    best = None
    for k in PNP_FOCALS:
        f = k * max(h, w)
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        ok, rvec, tvec = cv2.solvePnP(Xc, x, K, np.zeros(4), flags=cv2.SOLVEPNP_EPNP)
        if not ok:
            continue
        ok, rvec, tvec = cv2.solvePnP(Xc, x, K, np.zeros(4), rvec, tvec, True,
                                      cv2.SOLVEPNP_ITERATIVE)
        if not ok or tvec[2, 0] <= 0:
            continue
        err = np.linalg.norm(cv2.projectPoints(Xc, rvec, tvec, K, np.zeros(4))[0] - x, axis=2).mean()
        if best is None or err < best[0]:
            best = (err, K, cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    return None if best is None else best[1:]


def landmark_yaw_deg(shape, lm) -> float | None:
    """Head yaw (degrees, 0 = frontal) implied by the landmarks (PnP of the template points).

    Same convention as :func:`mitsuface.align_rigid.head_yaw_from_camera`.
    """
    pose = _landmark_pnp(shape, lm)
    if pose is None:
        return None
    f = pose[1][2]
    return float(np.degrees(np.arctan2(-f[0], -f[2])))


#: :func:`mirror_check_landmarks`: the mirrored photo's landmarks replace the given ones when
#: they imply a head yaw larger by more than this (degrees), on the same side.
MIRROR_YAW_GAIN = 8.0


@lru_cache(maxsize=1)
def _mirror_table() -> np.ndarray:
    """(478,) int64 left/right mirror permutation of the MediaPipe landmarks
    (``tools/make_landmark_mirror.py``; ``mirror[33] = 263`` etc., midline points map to themselves)."""
    from pathlib import Path
    return np.load(Path(__file__).parent / "data" / "mediapipe_mirror.npy").astype(np.int64)


def mirror_landmarks(image_rgb8: np.ndarray, face_px: float = 0.0):
    """Landmarks of ``image_rgb8`` detected on its mirror image and mapped back (None if no face).

    x → W − 1 − x, and landmark i takes the mirrored detection of its mirror partner
    (:func:`_mirror_table`), so that index i means the same face point as in a direct detection.
    face_px: the face size (px) for :func:`detect_at_face_size` (0: the photo as it is).
    """
    from mitsuface.types import Landmarks
    h, w = image_rgb8.shape[:2]
    lm = detect_at_face_size(image_rgb8, face_px, mirror=True)
    if lm is None or len(lm.xy) < 478:
        return None
    mir = _mirror_table()
    xy = lm.xy[:478].copy()
    xy[:, 0] = (w - 1) - xy[:, 0]
    return Landmarks(xy[mir], lm.z[:478][mir].copy(), lm.width, lm.height, lm.tracker)


def mirror_check_landmarks(image_rgb8: np.ndarray, lm):
    """The mirrored photo's landmarks when they are more credible than ``lm``, else None.

    MediaPipe is not mirror-symmetric: on a turned face it sometimes returns a face turned
    too little (a synthetic −45° view: −28° by PnP, its mesh 30 px off the photo's features;
    the mirrored photo gives −46°). It underestimates turns rather than overstating them, so
    the detection that implies the larger turn on the same side is taken, when larger by
    more than :data:`MIRROR_YAW_GAIN` and not a near-profile (|yaw| ≤ :data:`PROFILE_YAW_DEG`).
    On seeds 1–10 at 0/±45° this switches 2 of 30 views (seed 8 −45°: silhouette 0.64 → 0.97).
    """
    shape = image_rgb8.shape[:2]
    yaw = landmark_yaw_deg(shape, lm)
    if yaw is None or abs(yaw) > PROFILE_YAW_DEG:
        return None
    m = mirror_landmarks(image_rgb8, landmark_face_px(lm))
    if m is None:
        return None
    yaw_m = landmark_yaw_deg(shape, m)
    if (yaw_m is None or abs(yaw_m) > PROFILE_YAW_DEG or np.sign(yaw_m) != np.sign(yaw)
            or abs(yaw_m) <= abs(yaw) + MIRROR_YAW_GAIN):
        return None
    return m


def template_projection(shape, lm, template_name: str = "makehuman"):
    """The neutral template posed by PnP on the landmarks and ray-cast (the landmark prior).

    shape: (H, W) of the photo; lm: its :class:`~mitsuface.types.Landmarks`.
    The camera is unknown: the focal length is the best of :data:`PNP_FOCALS` by reprojection
    error. Returns ``(seg (H, W) uint8 SEG labels, neck (H, W) bool)`` — the template's face
    classes (incl. ears as skin) and its neck region as seen from the fitted camera.
    """
    from mitsuface.camera import Camera
    from mitsuface.render import raycast
    t, idx, X, lut, neck = _template_data(template_name)
    h, w = shape
    best = _landmark_pnp(shape, lm, template_name)
    if best is None:
        return np.zeros(shape, np.uint8), np.zeros(shape, bool)
    K, R, tv = best
    cam = Camera(K=K, width=w, height=h, R=R, t=tv)
    fid = raycast(t.mesh, cam)["face_id"]
    reg = np.full(fid.shape, 255, np.uint8)
    reg[fid >= 0] = t.region[fid[fid >= 0]]
    return lut[reg], reg == neck


def _landmark_labels(shape, lm) -> np.ndarray:
    """(H, W) uint8: the template-labelled tessellation and eye/mouth holes drawn with ``lm``."""
    import cv2
    tri, bary, labels = _atlas()
    xy, z = lm.xy, lm.z
    h, w = shape
    out = np.zeros((h, w), np.uint8)
    sh = 4  # sub-pixel bits
    # pixel centres are integers (OpenCV convention), which is what fillPoly's vertices mean
    polys = [(float(np.mean(z[list(c)])), np.array(c), lab)
             for c, lab in ((EYE_LEFT, 8), (EYE_RIGHT, 9), (LIPS_INNER, 5))]
    for k in range(len(tri)):
        polys.append((float(z[tri[k]].mean()), k, None))
    polys.sort(key=lambda p: -p[0])   # far (large z) first
    for _, item, lab in polys:
        if lab is not None:
            pts = np.round(xy[item] * (1 << sh)).astype(np.int32)
            cv2.fillPoly(out, [pts], int(lab), cv2.LINE_8, sh)
            continue
        corners = xy[tri[item]]                                  # (3, 2)
        sub = np.einsum("skc,cd->skd", bary, corners)            # (S, 3, 2)
        sub = np.round(sub * (1 << sh)).astype(np.int32)
        labs = labels[item]
        if np.all(labs == labs[0]):
            cv2.fillPoly(out, [np.round(corners * (1 << sh)).astype(np.int32)], int(labs[0]),
                         cv2.LINE_8, sh)
            continue
        for s in range(len(sub)):
            cv2.fillPoly(out, [sub[s]], int(labs[s]), cv2.LINE_8, sh)
    # landmark-mesh pixels labelled background by the atlas (e.g. hairline) stay background
    return out


def _grabcut(image_rgb8, sure_fg, probable_fg, sure_bg, iters: int = 4) -> np.ndarray:
    """Binary (H, W) bool GrabCut result from the seed masks (the rest: probable background)."""
    import cv2
    mask = np.full(sure_fg.shape, cv2.GC_PR_BGD, np.uint8)
    mask[probable_fg] = cv2.GC_PR_FGD
    mask[sure_bg] = cv2.GC_BGD
    mask[sure_fg] = cv2.GC_FGD
    if not (mask == cv2.GC_FGD).any() or not ((mask == cv2.GC_BGD) | (mask == cv2.GC_PR_BGD)).any():
        return sure_fg | probable_fg
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)   # deterministic GMM initialisation
    cv2.grabCut(np.ascontiguousarray(image_rgb8[..., ::-1]), mask, None, bgd, fgd, iters,
                cv2.GC_INIT_WITH_MASK)
    fg = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    return _largest_component(fg)


#: With a prior, landmarks implying a head yaw beyond this (degrees) are not used (the prior
#: path is taken): MediaPipe, not made for profiles, can return a wrong face there (one of the
#: ten synthetic left90 views: 77° for a true 90°, with its face 75 px off).
PROFILE_YAW_DEG = 65.0
#: Prior path: the prior eroded by this × √area is sure foreground.
PRIOR_CORE = 0.04
#: Prior path: the result is clipped to the prior dilated by this × √area.
PRIOR_BAND = 0.06
#: Landmark path: width of the probable-foreground band around mesh ∪ prior, × √(mesh area).
OUTER_BAND = 0.06
#: :func:`_readd_features`: band (× √area) and CIELab distance from the background colours
#: (12 against 18: far eye at −45° 0.675 → 0.722 mean IoU on seeds 1–10, the rest within 0.002;
#: 9 and 24 measured worse).
READD_BAND, READD_DIST = 0.03, 12.0
#: Skin-labelled pixels within the band of a brow are candidates too (the brow's outer end on
#: the far-side outline; far brow at −45° 0.662 → 0.677, +45° 0.699 → 0.703, the rest ±0.002
#: on seeds 1–10; all skin pixels of the band measured worse: far eye at −45° −0.044).
READD_BROW_SKIN = True
#: The background colours are taken only within this × √area of the candidates (the global
#: ring holds the head hair, as dark as brow hair): far brow at +45° 0.703 → 0.717, −45°
#: 0.678 → 0.681, far eye at −45° −0.004 (0.04 and 0.06 within 0.004 of this).
READD_LOCAL = 0.1
#: The brow candidates (brow and skin pixels near a brow) are compared with the background
#: colours only where neither the landmark mesh nor the prior has face (labels 0), when ≥ 20
#: such ring pixels: the ring just outside the GrabCut cut can hold the face's own outer strip
#: that GrabCut dropped (dark at grazing angles, next to the far brow), as dark as brow hair
#: (seed 6 at −45°: 87 px of the far brow's outer end put back, all face, brow 0.583 → 0.768;
#: seeds 1–10 pipeline far brow −45° 0.689 → 0.699, +45° 0.715 → 0.713 (a few px changing the
#: common brow shift), the other classes unchanged).
READD_RING_OUTSIDE = True


def _readd_features(image_rgb8, fg, labels, scale) -> np.ndarray:
    """``fg`` plus the feature pixels (labels ≥ 2) just outside it unlike the background.

    GrabCut's face colour model is skin only, so a far-side eye or brow on the outline of a
    turned face can be cut off; the landmark mesh there may as well overshoot onto the
    background. A feature pixel (and, :data:`READD_BROW_SKIN`, a skin pixel near a brow)
    within the band outside ``fg`` is put back when its colour is farther than
    :data:`READD_DIST` from every cluster (k-means, 3) of the background in a ring around
    ``fg``, near the candidates (:data:`READD_LOCAL`); for the brow candidates that ring
    only where ``labels`` is 0 (:data:`READD_RING_OUTSIDE`); only pixels connected to ``fg``.
    image_rgb8: (H, W, 3) uint8; fg: (H, W) bool; labels: (H, W) uint8 fused SEG labels;
    scale: √(face area), px. Returns (H, W) bool.
    """
    import cv2
    band = cv2.dilate(fg.astype(np.uint8), _disk(READD_BAND * scale)).astype(bool) & ~fg
    cand = band & (labels >= 2)
    if READD_BROW_SKIN:
        brow = cv2.dilate(np.isin(labels, (6, 7)).astype(np.uint8), _disk(READD_BAND * scale)).astype(bool)
        cand |= band & brow & (labels == 1)
    if cand.sum() < 4:
        return fg
    ring = cv2.dilate(fg.astype(np.uint8), _disk(2 * READD_BAND * scale)).astype(bool) & ~fg & ~cand
    if READD_LOCAL:
        near = cv2.dilate(cand.astype(np.uint8), _disk(READD_LOCAL * scale)).astype(bool)
        if (ring & near).sum() >= 20:
            ring &= near
    if ring.sum() < 20:
        return fg
    lab = cv2.cvtColor(image_rgb8, cv2.COLOR_RGB2LAB).astype(np.float32)

    def dist(pixels, ring):     # CIELab distance of ``pixels`` from the nearest ring cluster
        cv2.setRNGSeed(0)
        _, _, centres = cv2.kmeans(lab[ring], 3, None, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER,
                                                         20, 0.5), 2, cv2.KMEANS_PP_CENTERS)
        return np.min(np.linalg.norm(lab[pixels][:, None] - centres[None], axis=2), axis=1)
    add = np.zeros_like(fg)
    add[cand] = dist(cand, ring) > READD_DIST
    if READD_RING_OUTSIDE and READD_BROW_SKIN:
        bc = cand & brow & np.isin(labels, (1, 6, 7))
        outside = ring & (labels == 0)
        if bc.any() and outside.sum() >= 20:
            add[bc] = dist(bc, outside) > READD_DIST
    return _largest_component(fg | add)


def _largest_component(m: np.ndarray) -> np.ndarray:
    import cv2
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=4)
    if n <= 1:
        return m
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    filled = (lab == big).astype(np.uint8)
    # fill holes (eyes, mouth shading) so the silhouette is one solid region
    cnts, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(filled, cnts, -1, 1, -1)
    return filled.astype(bool)


def _disk(r: int):
    import cv2
    r = max(1, int(r))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _check(image_rgb8, landmarks, prior):
    from mitsuface.detect_landmarks import as_rgb8
    img = as_rgb8(image_rgb8, "segment_face()")
    h, w = img.shape[:2]
    if landmarks is not None and (landmarks.width, landmarks.height) != (w, h):
        raise InputError(f"segment_face(): landmarks are for {landmarks.width}x{landmarks.height}, "
                         f"the image is {w}x{h}")
    if landmarks is not None and len(landmarks.xy) < 468:
        raise InputError(f"segment_face(): expected 478 MediaPipe landmarks, got {len(landmarks.xy)}")
    if prior is not None:
        prior = np.asarray(prior)
        if prior.shape != (h, w):
            raise InputError(f"segment_face(): prior is {prior.shape}, expected ({h}, {w})")
        if prior.dtype != np.uint8 or prior.max(initial=0) >= len(SEG_CLASSES):
            raise InputError("segment_face(): prior must be uint8 SEG labels 0.."
                             f"{len(SEG_CLASSES) - 1}")
        if not (prior > 0).any():
            prior = None
    if landmarks is None and prior is None:
        raise InputError("segment_face(): no landmarks (no face found) and no prior segmentation")
    return img, prior


def segment_face(image_rgb8: np.ndarray, landmarks=None, prior: np.ndarray | None = None, *,
                 register: bool = True, refine: bool = True, mirror_check: bool = True) -> np.ndarray:
    """§4.2 segmentation of a photo or render (see the module docstring for the method).

    image_rgb8: (H, W, 3) uint8 sRGB (or (H, W) grey).
    landmarks:  :class:`~mitsuface.types.Landmarks` (478 MediaPipe points, OpenCV pixels) or None;
                when their face is larger than :data:`LANDMARK_FACE_PX` they are detected
                again on the photo reduced to that face size (:func:`detect_at_face_size`).
    prior:      (H, W) uint8 SEG labels (e.g. the aligned template render's segmentation) or None;
                required when ``landmarks`` is None.
    register:   prior path only: first move the prior onto the photo's head outline
                (:func:`register_prior`; the profile views' pose prior is tens of pixels off).
    refine:     snap the brows and eyes to the photo's colours (:func:`refine_features`) and
                the lips to the mouth line (:func:`align_lips`).
    mirror_check: landmarks given: also detect on the mirrored photo and use those landmarks
                (dropping ``prior``) when they imply a clearly larger head turn
                (:func:`mirror_check_landmarks`).
    Returns (H, W) uint8 labels, index into :data:`SEG_CLASSES`.
    """
    img, prior = _check(image_rgb8, landmarks, prior)
    h, w = img.shape[:2]
    if landmarks is not None and landmark_face_px(landmarks) > LANDMARK_FACE_PX:
        # a large face: the landmarks again, detected at the face size MediaPipe resolves
        # (:data:`LANDMARK_FACE_PX`), so that they do not depend on the photo's resolution
        # (detect_landmarks already does this; landmarks from elsewhere may be full-size ones)
        small = detect_at_face_size(img, landmark_face_px(landmarks))
        if small is not None and len(small.xy) >= 468:
            landmarks = small
    if landmarks is not None and mirror_check:
        better = mirror_check_landmarks(img, landmarks)
        if better is not None:
            # the given landmarks under-state the head turn; the prior, fitted to them by the
            # align stage, is not trusted either: the template projection takes its place
            landmarks, prior = better, None
    if landmarks is not None and prior is not None:
        yaw = landmark_yaw_deg((h, w), landmarks)
        if yaw is None or abs(yaw) > PROFILE_YAW_DEG:
            landmarks = None   # a near-profile: the landmarker's points are unreliable there
    if landmarks is not None:
        import cv2
        # a mouth opening thinner than the class allows is the lip line of a closed mouth
        # (merge_thin_mouth): lips before the fusion, so that it does not steer align_lips
        inner = merge_thin_mouth(_landmark_labels((h, w), landmarks))
        mesh = inner > 0
        scale = np.sqrt(max(mesh.sum(), 1))            # ~ face size, px
        if prior is None:
            proj, neck = template_projection((h, w), landmarks)
        else:
            proj, neck = prior, np.zeros((h, w), bool)
        face_p = (proj > 0) | mesh
        skin = cv2.erode((inner == 1).astype(np.uint8), _disk(0.04 * scale)).astype(bool)
        sure_fg = skin | cv2.erode(face_p.astype(np.uint8), _disk(0.08 * scale)).astype(bool)
        outer = cv2.dilate(face_p.astype(np.uint8), _disk(OUTER_BAND * scale)).astype(bool)
        neck_bg = cv2.erode(neck.astype(np.uint8), _disk(0.02 * scale)).astype(bool) & ~mesh
        sure_bg = ~outer | neck_bg
        # colour models: skin only for the face (features painted with the skin median), the
        # neck (same colour as the face) painted with the background so it cannot teach either
        work = img.copy()
        if skin.any():
            # not near the outline: there the far-side brow/eye of the landmark mesh may lie
            # on the background, which must keep its colour
            inside = cv2.erode(face_p.astype(np.uint8), _disk(0.05 * scale)).astype(bool)
            work[mesh & ~skin & inside] = np.median(img[skin], axis=0)
        if (~outer).any():
            work[neck_bg] = np.median(img[~outer], axis=0)
        # the mesh is not forced into the silhouette: on the far side of a turned face the
        # landmarker's contour overshoots the face outline into the background
        fg = _grabcut(work, sure_fg & ~sure_bg, outer & ~sure_fg & ~sure_bg, sure_bg) | sure_fg
        fg = _largest_component(fg & outer & ~neck_bg)
        inner = _fuse_labels(inner, proj, FUSE_WEIGHT if prior is None else PRIOR_FUSE_WEIGHT)
        fg = _readd_features(img, fg, inner, scale)
    else:
        import cv2
        if register:
            prior = register_prior(img, prior)
        pm = (prior > 0).astype(np.uint8)
        scale = np.sqrt(max(pm.sum(), 1))
        sure_fg = cv2.erode(pm, _disk(PRIOR_CORE * scale)).astype(bool)
        outer = cv2.dilate(pm, _disk(PRIOR_BAND * scale)).astype(bool)
        if PRIOR_FRONT and scale >= 8:
            outer |= _head_front(prior, head_mask(img, pm > 0))
        if PRIOR_BACK and scale >= 8:
            outer |= _behind_prior(prior, PRIOR_BACK * scale)
        work = img
        if PRIOR_NECK and scale >= 8:
            # below the jaw: the skin-coloured neck, sure background painted with the
            # background's colour (as the landmark path does with the template's neck)
            neck = _below_prior(prior) & outer
            outer &= ~neck
            if neck.any() and (~outer & ~neck).any():
                work = img.copy()
                work[neck] = np.median(img[~outer & ~neck], axis=0)
        probable = outer & ~sure_fg
        fg = _grabcut(work, sure_fg, probable, ~outer)
        inner = np.where(fg, prior, 0).astype(np.uint8)
    out = np.where(fg, np.maximum(inner, 1), 0).astype(np.uint8)
    out[fg & (inner > 1)] = inner[fg & (inner > 1)]
    if refine:
        out = refine_features(img, out)
        out = align_lips(img, out)
    return merge_thin_mouth(out)


#: Prior path: the head in front of the (registered) prior, towards the nose, may be face
#: (:func:`_head_front`): it joins the probable foreground (seeds 1–10, silhouette at +90°
#: 0.930 → 0.942, −90° 0.959 → 0.957; a wider band all round, 0.09 or 0.12, lost 0.01–0.05).
PRIOR_FRONT = True


def _head_front(prior: np.ndarray, head: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of ``head`` in front of ``prior``'s face, row by row.

    A profile's face is the front of the head: where the registered prior stops short of the
    head outline on the side it looks to (its nose side), the head pixels beyond the prior's
    frontmost pixel of the row, within the prior's rows, are face or hair, not background;
    GrabCut decides by colour. Empty when the prior has no nose (facing unknown).
    """
    out = np.zeros(prior.shape, bool)
    pm = prior > 0
    nose = prior == SEG_CLASSES.index("nose")
    if nose.sum() <= 10:
        return out
    facing = np.sign(np.nonzero(nose)[1].mean() - np.nonzero(pm)[1].mean())
    xs = np.arange(prior.shape[1])
    for y in np.nonzero(pm.any(1))[0]:
        row = np.nonzero(pm[y])[0]
        out[y] = head[y] & ((xs > row.max()) if facing > 0 else (xs < row.min()))
    return out


#: Prior path: behind the prior (away from the nose) and above the nose's lowest row the
#: band is this × √area (:func:`_behind_prior`): there the face borders hair or the ear,
#: not the skin-coloured neck, and GrabCut can tell them apart by colour; a registered prior
#: that is too small or too far forward cut the cheek and temple (seeds 1–10, silhouette at
#: +90°/−90° 0.942/0.957 → 0.950/0.961; 0.08: 0.948/0.962, 0.13: 0.952/0.959, 0.2: seed 5,
#: bald, 0.88 → 0.83; that bald subject at −90° 0.93 → 0.89 even at 0.1: scalp taken as face).
PRIOR_BACK = 0.1


def _behind_prior(prior: np.ndarray, r: float) -> np.ndarray:
    """(H, W) bool: the prior dilated by ``r`` px, behind it (away from its nose: the columns
    behind the nose's mean column) and above the nose's lowest row (hair or ear there, not
    the neck). Empty when the prior has no nose."""
    import cv2
    out = np.zeros(prior.shape, bool)
    pm = prior > 0
    nose = prior == SEG_CLASSES.index("nose")
    if nose.sum() <= 10:
        return out
    ny, nx = np.nonzero(nose)
    facing = np.sign(nx.mean() - np.nonzero(pm)[1].mean())
    d = cv2.dilate(pm.astype(np.uint8), _disk(r)).astype(bool)
    xs = np.arange(prior.shape[1])[None, :]
    back = (xs < nx.mean()) if facing > 0 else (xs > nx.mean())
    d &= back
    d[ny.max():] = False
    return d


#: Prior path: the band pixels below the (registered) prior (:func:`_below_prior`: the neck
#: side of the jaw and chin) are sure background, painted with the background's median colour
#: for GrabCut's colour models. The neck is skin-coloured: GrabCut, given the band there as
#: probable foreground, took it to the band's edge (≈ 1000–1400 px of false face below the jaw
#: on the well-registered profiles, seeds 1–10); the face/neck boundary is the template's,
#: which the prior carries (the landmark path uses the template projection's neck the same
#: way). As sure background unpainted it taught the background model skin and cut the face
#: (+90° 0.950 → 0.946); the whole 45° cone without the lip-row limit took the upper lip in
#: front of the mouth (+90° upper lip 0.339 → 0.325). Seeds 1–10 pipeline silhouette at
#: +90°/−90° 0.950/0.961 → 0.954/0.966 (8 of 10 seeds up at each; seeds 1, 5, 8 at +90°,
#: whose registered prior is too small, 0.92/0.884/0.909 → 0.914/0.878/0.904: the jaw line
#: of a too-small prior is too high); lower lip −0.004/−0.007, skin +0.005/+0.004; 0°/±45°
#: (landmark path) unchanged; held-out 11–12 0.904/0.893 → 0.916/0.900.
PRIOR_NECK = True


def _below_prior(prior: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels outside ``prior``'s face ((H, W) uint8 SEG labels) that lie
    below it, under the mouth: the direction from their nearest prior face pixel is within 45°
    of straight down (image +y) — beneath the chin and the jaw line, not behind or in front of
    the face — and their row is below the prior's lowest lip pixel (classes 3–5; else its
    lowest nose pixel), so that the profile's concavities under the nose and the lower lip,
    face in front of the mouth, are not included. Empty when the prior has neither."""
    from scipy.ndimage import distance_transform_edt
    pm = prior > 0
    mouth = np.isin(prior, (3, 4, 5))
    if not mouth.any():
        mouth = prior == SEG_CLASSES.index("nose")
    if not mouth.any():
        return np.zeros(pm.shape, bool)
    dist, (iy, _) = distance_transform_edt(~pm, return_indices=True)
    yy = np.arange(pm.shape[0])[:, None]
    out = ~pm & ((yy - iy) > np.cos(np.radians(45.0)) * dist)
    out[: np.nonzero(mouth.any(1))[0].max() + 1] = False
    return out


def head_mask(image_rgb8: np.ndarray, face: np.ndarray, margin: float = 0.45) -> np.ndarray:
    """(H, W) bool head (face, hair, neck) vs background: GrabCut from the face mask's bounding box.

    face: (H, W) bool rough face region (a prior); the box is grown by ``margin`` × √area.
    """
    import cv2
    h, w = face.shape
    ys, xs = np.nonzero(face)
    m = margin * np.sqrt(face.sum())
    x0, x1 = int(max(xs.min() - m, 1)), int(min(xs.max() + m, w - 2))
    y0, y1 = int(max(ys.min() - m, 1)), int(min(ys.max() + m, h - 2))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return face.copy()
    mask = np.zeros((h, w), np.uint8)
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)   # GrabCut's GMM initialisation (k-means) draws from OpenCV's global RNG
    cv2.grabCut(np.ascontiguousarray(image_rgb8[..., ::-1]), mask, (x0, y0, x1 - x0, y1 - y0),
                bgd, fgd, 4, cv2.GC_INIT_WITH_RECT)
    return _largest_component((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD))


#: Search of :func:`register_prior`: shifts within ± REG_SHIFT × √area, scales, aspect ratios
#: (x scale / y scale: a yaw error of the pose prior mostly narrows or widens the profile).
REG_SHIFT, REG_SCALES, REG_ASPECTS = 0.4, np.arange(0.85, 1.36, 0.05), (0.9, 0.95, 1.0, 1.05, 1.1)


def register_prior(image_rgb8: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """(H, W) uint8 ``prior`` moved (shift, scale, aspect) onto the photo's head outline.

    The full-profile views have no landmarks; their prior is the fitted template rendered
    from the front camera turned by the nominal ±90°, off by 20–80 px at 512² on the synthetic
    set (the head turns about the neck, not about the template origin; distance and yaw
    differ). The face's outer contour is, where it meets the background, the head's
    outline: a chamfer match of the prior's contour against the outline of :func:`head_mask`
    (distance truncated at 0.06 √area) plus a penalty (×2) for prior pixels outside the head,
    minimised over shifts and scales (coarse grid, then a 2-px refinement with aspect ratios).
    """
    import cv2
    pm = (prior > 0).astype(np.uint8)
    h, w = pm.shape
    scale = float(np.sqrt(pm.sum()))
    if scale < 8:
        return prior
    H = head_mask(image_rgb8, pm > 0)
    edge = cv2.morphologyEx(H.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    tau = 0.06 * scale
    D = np.minimum(cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3), tau) / tau
    cnts, _ = cv2.findContours(pm, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    bpts = np.concatenate([c[:, 0] for c in cnts]).astype(np.float64)
    # Only the contour on the side the face looks to (towards the nose): it meets the
    # background; the back of the face region borders hair or ears, inside the head.
    nose = prior == SEG_CLASSES.index("nose")
    if nose.sum() > 10:
        facing = np.sign(np.nonzero(nose)[1].mean() - np.nonzero(pm)[1].mean())
        g = cv2.GaussianBlur(pm.astype(np.float32), (0, 0), 3.0)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0)[bpts[:, 1].astype(int), bpts[:, 0].astype(int)]
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1)[bpts[:, 1].astype(int), bpts[:, 0].astype(int)]
        front = -gx * facing > 0.3 * np.hypot(gx, gy)
        if front.sum() > 20:
            bpts = np.concatenate([bpts, bpts[front]])   # the front counted twice
    bpts = bpts[:: max(1, len(bpts) // 500)]
    ys, xs = np.nonzero(pm)
    ipts = np.stack([xs, ys], 1).astype(np.float64)[:: max(1, len(xs) // 600)]
    c0 = ipts.mean(0)

    def search(shifts, scales):
        best = (np.inf, None)
        for sx, sy in scales:
            sc = np.array([sx, sy])
            bp, ip = (bpts - c0) * sc + c0, (ipts - c0) * sc + c0
            bx = np.clip(np.round(bp[None, :, 0] + shifts[:, None, 0]).astype(int), 0, w - 1)
            by = np.clip(np.round(bp[None, :, 1] + shifts[:, None, 1]).astype(int), 0, h - 1)
            ix = np.clip(np.round(ip[None, :, 0] + shifts[:, None, 0]).astype(int), 0, w - 1)
            iy = np.clip(np.round(ip[None, :, 1] + shifts[:, None, 1]).astype(int), 0, h - 1)
            cost = D[by, bx].mean(1) + 2.0 * (~H[iy, ix]).mean(1)
            k = int(np.argmin(cost))
            if cost[k] < best[0]:
                best = (float(cost[k]), (sx, sy, shifts[k]))
        return best[1]

    r = int(REG_SHIFT * scale)
    g = np.arange(-r, r + 1, 6)
    sx, sy, d = search(np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), [(s, s) for s in REG_SCALES])
    g = np.arange(-6, 7, 2)
    fine = [(sx * a * f, sy * f) for a in REG_ASPECTS for f in (0.975, 1.0, 1.025)]
    sx, sy, d = search(d + np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), fine)
    M = np.array([[sx, 0, (1 - sx) * c0[0] + d[0]], [0, sy, (1 - sy) * c0[1] + d[1]]])
    return cv2.warpAffine(prior, M, (w, h), flags=cv2.INTER_NEAREST)


#: Groups of classes moved together by :func:`refine_features` (brows and eyes differ from
#: skin in colour — brow hair darker, sclera lighter, iris darker —, the lips redder).
REFINE_GROUPS = ((6,), (7,), (8,), (9,))
#: Classes re-cut by a local GrabCut in :func:`refine_features` (the eyes: sclera and iris
#: against skin have clear edges; shifting them as a whole measured worse).
REFINE_GRABCUT = (8, 9)
#: (The lips as one group, ``(3, 4, 5)``, measured worse: upper lip −0.02 to −0.03 at 0°/45°.)
#: :func:`_refine_grabcut` keeps the region as it was when the cut keeps less than this of it.
REFINE_KEEP = 0.6
#: Least fraction of a shifted region that must stay inside the face, per group (a far-side
#: brow lies on the outline and may move partly over it, the part outside being dropped:
#: far brows +0.06 IoU at 45°; for the eyes it lost 0.02). Default 1.
REFINE_INSIDE = {(6,): 0.8, (7,): 0.8}
#: Largest shift tried, × √(face area) (≈ 6 px for a 250-px face).
REFINE_SHIFT = 0.025
#: Per-group largest shift replacing :data:`REFINE_SHIFT` (when ``max_shift`` is left at it):
#: the eyes ≈ 4 px (far eye at +45°/−45° 0.69/0.67 → 0.73/0.68 mean IoU against 0.025).
REFINE_GROUP_SHIFT = {(8,): 0.018, (9,): 0.018}


#: :func:`_refine_brows_joint`: largest common shift of the two brows (× √face area) and the
#: score penalty per px of shift (0 and 0.05 gave the same shifts; 0.025 and 0.05 √area the
#: same means within 0.01).
BROW_SHIFT, BROW_PENALTY = 0.035, 0.02
#: Then each brow alone within ± BROW_LOCAL px of the common shift, penalty per px (1 px:
#: seeds 1–10, far brow −45° 0.681 → 0.689, near brows +0.004 to +0.013, far brow +45°
#: 0.717 → 0.715; 2 px gained less).
BROW_LOCAL, BROW_LOCAL_PENALTY = 1, 0.5


#: The brow scores of :func:`_refine_brows_joint` are means over the pixels inside the face
#: only, the part of a shifted brow that is kept (a far-side brow on the outline moved partly
#: over it: the pixels outside, d = 0, pulled the mean down and held it back from the outline;
#: seeds 1–10 pipeline, on top of :data:`READD_RING_OUTSIDE`: far brow +45° 0.713 → 0.719,
#: −45° 0.699 → 0.721; the near brows, through the common shift, 0.818 → 0.812 at +45°, 0.837
#: unchanged at −45°; front unchanged; standalone far brows 0.679/0.699 → 0.700/0.702).
BROW_SCORE_INSIDE = True


def _brow_score(d, face, py, px, sy, sx) -> float:
    """Contrast term of :func:`_refine_brows_joint` for one brow: mean d over its shifted
    pixels (py, px) minus mean d over its shifted ring (sy, sx), each over the pixels inside
    ``face`` ((H, W) bool) only when :data:`BROW_SCORE_INSIDE`. d: (H, W) float darkness."""
    if not BROW_SCORE_INSIDE:
        return float(d[py, px].mean() - d[sy, sx].mean())
    fi, fr = face[py, px], face[sy, sx]
    return float((d[py[fi], px[fi]].mean() if fi.any() else 0.0)
                 - (d[sy[fr], sx[fr]].mean() if fr.any() else 0.0))


def _refine_brows_joint(lab: np.ndarray, seg: np.ndarray, max_shift: float = BROW_SHIFT) -> np.ndarray:
    """(H, W) uint8 ``seg`` with both brows (6, 7) moved by one common integer shift (dy, dx).

    Their displacement from the photo's brows comes mostly from the head pose of the prior /
    landmarks, common to both; the far-side brow of a turned face, foreshortened on the
    outline, has too little contrast of its own to be placed alone. Per brow b, the darkness
    map d_b = max(L_ref,b − L, 0) (CIELab lightness below the median of the skin in a ring
    around b; brow hair is darker than skin, the background may be lighter or darker and is
    excluded as outside the face); the shift maximises Σ_b (mean d_b inside b − mean d_b in a
    2-px ring around b, both over the pixels inside the face, :data:`BROW_SCORE_INSIDE`)
    − :data:`BROW_PENALTY` |(dy, dx)| within ± ``max_shift`` √area, each
    brow keeping ≥ :data:`REFINE_INSIDE` of itself inside the face; then each brow alone
    maximises its own term within ± :data:`BROW_LOCAL` px of that shift (penalty
    :data:`BROW_LOCAL_PENALTY` per px). Pixels a brow leaves become skin; it takes pixels only
    from skin. lab: (H, W, 3) float32 CIELab of the photo.
    """
    import cv2
    out = seg.copy()
    h, w = seg.shape
    face = seg > 0
    k = max(2, int(round(max_shift * np.sqrt(face.sum()))))
    brows = []
    for c in (6, 7):
        R = out == c
        if R.sum() < 12:
            continue
        ring_ref = cv2.dilate(R.astype(np.uint8), _disk(k + 3)).astype(bool) & (out == 1)
        if ring_ref.sum() < 12:
            continue
        d = np.maximum(np.median(lab[..., 0][ring_ref]) - lab[..., 0], 0.0)
        d[~face] = 0.0
        ry, rx = np.nonzero(R)
        qy, qx = np.nonzero(cv2.dilate(R.astype(np.uint8), _disk(2)).astype(bool) & ~R)
        brows.append((c, d, ry, rx, qy, qx, REFINE_INSIDE.get((c,), 1.0)))
    if not brows:
        return out
    best, bd = -np.inf, (0, 0)
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            sc, ok_all = -BROW_PENALTY * np.hypot(dx, dy), True
            for c, d, ry, rx, qy, qx, min_inside in brows:
                py, px = ry + dy, rx + dx
                ok = (py >= 0) & (py < h) & (px >= 0) & (px < w)
                if ok.mean() < 0.98 or face[py[ok], px[ok]].mean() < min_inside:
                    ok_all = False
                    break
                sy, sx = np.clip(qy + dy, 0, h - 1), np.clip(qx + dx, 0, w - 1)
                sc += _brow_score(d, face, py[ok], px[ok], sy, sx)
            if ok_all and sc > best:
                best, bd = sc, (dy, dx)
    per = {}
    for c, d, ry, rx, qy, qx, min_inside in brows:
        bb, per[c] = -np.inf, bd
        for ey in range(-BROW_LOCAL, BROW_LOCAL + 1):
            for ex in range(-BROW_LOCAL, BROW_LOCAL + 1):
                py, px = ry + bd[0] + ey, rx + bd[1] + ex
                ok = (py >= 0) & (py < h) & (px >= 0) & (px < w)
                if ok.mean() < 0.98 or face[py[ok], px[ok]].mean() < min_inside:
                    continue
                sy = np.clip(qy + bd[0] + ey, 0, h - 1)
                sx = np.clip(qx + bd[1] + ex, 0, w - 1)
                sc = _brow_score(d, face, py[ok], px[ok], sy, sx) - BROW_LOCAL_PENALTY * np.hypot(ey, ex)
                if sc > bb:
                    bb, per[c] = sc, (bd[0] + ey, bd[1] + ex)
    if all(v == (0, 0) for v in per.values()):
        return out
    moved = np.zeros_like(out)
    for c, d, ry, rx, qy, qx, _ in brows:
        dy, dx = per[c]
        py, px = ry + dy, rx + dx
        ok = (py >= 0) & (py < h) & (px >= 0) & (px < w)
        moved[py[ok], px[ok]] = c
        out[ry, rx] = 1
    take = (moved > 0) & ((out == 1) | np.isin(out, (6, 7)))
    out[take] = moved[take]
    return out


def refine_features(image_rgb8: np.ndarray, seg: np.ndarray, groups=REFINE_GROUPS,
                    max_shift: float = REFINE_SHIFT, grabcut_classes=REFINE_GRABCUT,
                    joint_brows: bool = True) -> np.ndarray:
    """(H, W) uint8 ``seg`` with each brow and eye moved onto the photo's features.

    The region shapes come from the template (landmark mesh / aligned render); their position
    is a few pixels off on a turned face. ``joint_brows``: the brows are first moved together
    by :func:`_refine_brows_joint` and left out of ``groups`` (seeds 1–10, pipeline prior,
    common shift only: far brow at +45°/−45° 0.595/0.663 → 0.699/0.662 mean IoU, near brows
    0.759/0.812 → 0.811/0.822, front within 0.007, against each brow alone with the
    contrast below).
    Per group: the contrast map f = CIELab distance from
    the local skin colour (median over the skin pixels in a ring around the group); the region
    is shifted rigidly (integer px within ± ``max_shift`` √area) to maximise mean f inside minus
    mean f in a 2-px ring around it, staying inside the face. Pixels it leaves become skin;
    it takes pixels only from skin. Then the classes ``grabcut_classes`` are re-cut by
    :func:`_refine_grabcut`. (Measured on the synthetic set: brows shifted +0.06 IoU front,
    +0.17 at 45°; shifting the eyes or the lips lost 0.04 and 0.2.)
    """
    import cv2
    out = seg.copy()
    h, w = seg.shape
    face = seg > 0
    kmax = max(2, int(round(max_shift * np.sqrt(face.sum()))))
    lab = cv2.cvtColor(cv2.GaussianBlur(image_rgb8, (0, 0), 1.0), cv2.COLOR_RGB2LAB).astype(np.float32)
    if joint_brows:
        out = _refine_brows_joint(lab, out)
        groups = [g for g in groups if not set(g) & {6, 7}]
    for g in groups:
        R = np.isin(out, g)
        n = int(R.sum())
        if n < 12:
            continue
        k = kmax
        if max_shift == REFINE_SHIFT and tuple(g) in REFINE_GROUP_SHIFT:
            k = max(2, int(round(REFINE_GROUP_SHIFT[tuple(g)] * np.sqrt(face.sum()))))
        ys, xs = np.nonzero(R)
        m = k + 4
        y0, y1 = max(ys.min() - m, 0), min(ys.max() + m + 1, h)
        x0, x1 = max(xs.min() - m, 0), min(xs.max() + m + 1, w)
        Rc, Oc, Fc = R[y0:y1, x0:x1], out[y0:y1, x0:x1], face[y0:y1, x0:x1]
        ring_ref = cv2.dilate(Rc.astype(np.uint8), _disk(k + 3)).astype(bool) & (Oc == 1)
        if ring_ref.sum() < 12:
            continue
        L = lab[y0:y1, x0:x1]
        ref = np.median(L[ring_ref], axis=0)
        if set(g) & {3, 4}:     # lips: redder than skin (a* up), not merely darker
            f = np.maximum(L[..., 1] - ref[1], 0.0)
        else:
            f = np.linalg.norm(L - ref, axis=2)
        f[~Fc] = 0.0
        ring = cv2.dilate(Rc.astype(np.uint8), _disk(2)).astype(bool) & ~Rc
        ry, rx = np.nonzero(Rc)
        qy, qx = np.nonzero(ring)
        min_inside = REFINE_INSIDE.get(g, 1.0)
        best, bd = -np.inf, (0, 0)
        hh, ww = Rc.shape
        for dy in range(-k, k + 1):
            for dx in range(-k, k + 1):
                py, px = ry + dy, rx + dx
                ok = (py >= 0) & (py < hh) & (px >= 0) & (px < ww)
                if ok.mean() < 0.98 or Fc[py[ok], px[ok]].mean() < min_inside:
                    continue
                sy, sx = np.clip(qy + dy, 0, hh - 1), np.clip(qx + dx, 0, ww - 1)
                sc = f[py[ok], px[ok]].mean() - f[sy, sx].mean() - 0.02 * np.hypot(dx, dy)
                if sc > best:
                    best, bd = sc, (dy, dx)
        if bd == (0, 0):
            continue
        moved = np.zeros_like(Oc)
        dy, dx = bd
        py, px = ry + dy, rx + dx
        ok = (py >= 0) & (py < hh) & (px >= 0) & (px < ww)
        moved[py[ok], px[ok]] = Oc[ry[ok], rx[ok]]
        Oc[Rc & (moved == 0)] = 1
        take = (moved > 0) & ((Oc == 1) | np.isin(Oc, g))
        Oc[take] = moved[take]
    for c in grabcut_classes:
        out = _refine_grabcut(image_rgb8, out, c)
    return out


#: :func:`align_lips`: largest vertical shift (× √face area), the least half-height (px) of the
#: dark-line detector, and the score penalty per px of shift.
LIPS_SHIFT, LIPS_RIDGE_OFF, LIPS_PENALTY = 0.06, 2, 0.02
#: The detector's half-height scales with the face: max(LIPS_RIDGE_OFF, LIPS_RIDGE_FRAC × √face
#: area) (2 px for the 512² faces, √area 250–330 px; 4–5 px at 1024²).
LIPS_RIDGE_FRAC = 0.007
#: Where a column has a mouth opening (class 5) of height n, the detector's half-height is
#: that + ⌈n/2⌉: it compares the opening's centre with the lips above and below it, not with
#: the dark opening itself (an open mouth, seeds 1–4 with jawOpen 0.3, frontal, ambient,
#: template prior: inner_mouth 0.44 → 0.78 mean IoU at 512², 0.30 → 0.79 at 1024²; closed
#: mouths unchanged).
LIPS_RIDGE_SPAN = True


def align_lips(image_rgb8: np.ndarray, seg: np.ndarray, max_shift: float = LIPS_SHIFT) -> np.ndarray:
    """(H, W) uint8 ``seg`` with the lips (upper, lower, mouth opening) moved vertically onto the
    photo's mouth line.

    Between closed or slightly parted lips the photo has a thin dark line (the mouth line /
    opening), a feature that does not depend on skin or lip colour. The split between the
    upper lip (3) and lower lip or mouth opening (4, 5) of ``seg`` is traced per column (the
    central 80 % of the columns); the lip group is shifted rigidly by the integer dy within
    ± ``max_shift`` √area that maximises the mean dark-line response
    r = ½ (L(y − o) + L(y + o)) − L(y) (CIELab lightness, σ = 1 px)
    along the shifted split, minus :data:`LIPS_PENALTY` |dy|; o per column: at least
    :data:`LIPS_RIDGE_OFF` px, :data:`LIPS_RIDGE_FRAC` √area, plus half the opening
    (:data:`LIPS_RIDGE_SPAN`). Pixels it leaves become skin; it
    takes pixels only from skin. (The landmarks' inner lip contour on a 45° view is often a few
    px, once 15 px, off the mouth line; measured on seeds 1–10 at +45°/−45°, pipeline prior:
    upper lip 0.68/0.66 → 0.76/0.68, lower lip 0.73/0.70 → 0.81/0.72 mean IoU, front
    unchanged; a search of ± 0.03 √area gained half of that. Re-splitting each column at its
    own darkest row measured worse.)
    """
    import cv2
    out = seg.copy()
    R = np.isin(seg, (3, 4, 5))
    if R.sum() < 30 or not (seg == 3).any() or not (seg == 4).any():
        return out
    h, w = seg.shape
    k = max(2, int(round(max_shift * np.sqrt((seg > 0).sum()))))
    L = cv2.GaussianBlur(cv2.cvtColor(image_rgb8, cv2.COLOR_RGB2LAB)[..., 0].astype(np.float32),
                         (0, 0), 1.0)
    o = max(LIPS_RIDGE_OFF, int(round(LIPS_RIDGE_FRAC * np.sqrt((seg > 0).sum()))))
    cols, rows, offs = [], [], []
    for x in np.nonzero(R.any(0))[0]:
        c = seg[:, x]
        y3, y45, y5 = np.nonzero(c == 3)[0], np.nonzero((c == 4) | (c == 5))[0], np.nonzero(c == 5)[0]
        if len(y3) == 0 or len(y45) == 0:
            continue
        cols.append(x)
        rows.append(y5.mean() if len(y5) else 0.5 * (y3.max() + y45.min()))
        offs.append(o + (len(y5) + 1) // 2 if LIPS_RIDGE_SPAN else o)
    n = len(cols)
    if n < 6:
        return out
    a, b = int(0.1 * n), max(int(0.9 * n), int(0.1 * n) + 1)
    cols, rows, offs = np.array(cols[a:b]), np.array(rows[a:b]), np.array(offs[a:b])
    best, bdy = -np.inf, 0
    for dy in range(-k, k + 1):
        yy = np.clip(np.round(rows + dy).astype(int), 0, h - 1)
        ya, yb = np.clip(yy - offs, 0, h - 1), np.clip(yy + offs, 0, h - 1)
        sc = (0.5 * (L[ya, cols] + L[yb, cols]) - L[yy, cols]).mean() - LIPS_PENALTY * abs(dy)
        if sc > best:
            best, bdy = sc, dy
    if bdy == 0:
        return out
    ry, rx = np.nonzero(R)
    py = ry + bdy
    ok = (py >= 0) & (py < h)
    moved = np.zeros_like(seg)
    moved[py[ok], rx[ok]] = seg[ry[ok], rx[ok]]
    out[R & (moved == 0)] = 1
    take = (moved > 0) & ((out == 1) | np.isin(out, (3, 4, 5)))
    out[take] = moved[take]
    return out


def _refine_grabcut(image_rgb8: np.ndarray, seg: np.ndarray, c) -> np.ndarray:
    """``seg`` with the region of class ``c`` re-cut by a GrabCut in a crop around it.

    The region R is probable foreground, a ring around it (≈ half its size) of skin probable
    background, the rest of the crop sure background; the result, closed and restricted to
    the components touching R and to skin ∪ R, replaces R (pixels leaving it become skin);
    kept as it is when the cut keeps less than :data:`REFINE_KEEP` of R.
    """
    import cv2
    group = tuple(np.atleast_1d(c))
    R = np.isin(seg, group)
    n = int(R.sum())
    if n < 12:
        return seg
    h, w = seg.shape
    r = max(3, int(round(0.5 * np.sqrt(n))))
    ys, xs = np.nonzero(R)
    y0, y1 = max(ys.min() - 2 * r, 0), min(ys.max() + 2 * r + 1, h)
    x0, x1 = max(xs.min() - 2 * r, 0), min(xs.max() + 2 * r + 1, w)
    Rc, Sc = R[y0:y1, x0:x1], seg[y0:y1, x0:x1]
    near = cv2.dilate(Rc.astype(np.uint8), _disk(r)).astype(bool)
    mask = np.full(Rc.shape, cv2.GC_BGD, np.uint8)
    mask[near & ((Sc == 1) | Rc)] = cv2.GC_PR_BGD
    mask[Rc] = cv2.GC_PR_FGD
    if not (mask == cv2.GC_BGD).any():
        return seg
    bgd, fgd = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(np.ascontiguousarray(image_rgb8[y0:y1, x0:x1, ::-1]), mask, None, bgd, fgd, 3,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return seg
    F = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    F = cv2.morphologyEx(F.astype(np.uint8), cv2.MORPH_CLOSE, _disk(max(1, r // 3))).astype(bool)
    _, lab = cv2.connectedComponents(F.astype(np.uint8), connectivity=8)
    F &= np.isin(lab, np.unique(lab[F & Rc])) & ((Sc == 1) | Rc)
    if F.sum() < REFINE_KEEP * n:
        return seg
    out = seg.copy()
    o = out[y0:y1, x0:x1]
    if len(group) > 1:   # a group (the lips): new pixels take the class of the nearest old one
        from scipy.ndimage import distance_transform_edt
        _, (iy, ix) = distance_transform_edt(~Rc, return_indices=True)
        lab_new = Sc[iy, ix]
    else:
        lab_new = np.full(Rc.shape, group[0], np.uint8)
    o[Rc & ~F] = 1
    o[F] = lab_new[F]
    return out


#: Weight of the template projection / prior against the landmark-mesh labels in
#: :func:`_fuse_labels`, and the blur (px) of each class indicator.
FUSE_WEIGHT, FUSE_SIGMA = 1.5, 1.5
#: The weight when the caller's ``prior`` (the align stage's fitted head at the fitted pose)
#: replaces the template projection: measured better than the landmark mesh for every class.
PRIOR_FUSE_WEIGHT = 10.0


def _fuse_labels(mesh_labels: np.ndarray, proj_labels: np.ndarray, weight: float = FUSE_WEIGHT) -> np.ndarray:
    """(H, W) uint8: per pixel the class c ≥ 1 maximising G_σ * [mesh = c] + w · G_σ * [proj = c].

    Two independent estimates of the same regions (the template's boundaries carried by the
    2-D landmarks, and the template posed in 3-D with true occlusion): each boundary of the
    result lies between theirs. Pixels that both call background stay 0; the mouth opening
    (inner lip contour) is taken from the landmarks alone.
    """
    import cv2
    score = np.stack([cv2.GaussianBlur((mesh_labels == c).astype(np.float32), (0, 0), FUSE_SIGMA)
                      + weight * cv2.GaussianBlur((proj_labels == c).astype(np.float32),
                                                       (0, 0), FUSE_SIGMA)
                      for c in range(1, len(SEG_CLASSES))])
    out = (1 + np.argmax(score, axis=0)).astype(np.uint8)
    out[(mesh_labels == 0) & (proj_labels == 0)] = 0
    out[mesh_labels == 5] = 5     # the neutral template's mouth is closed: the lips' contour decides
    return out


def segment_image(image_path, out_png, prior_png=None, colour: bool = False) -> list:
    """CLI helper: segment a photo file, write the label PNG (and ``<out>_colour.png``).

    Landmarks from :func:`mitsuface.detect_landmarks.detect_landmarks`; ``prior_png`` an (H, W)
    uint8 label PNG. Returns the written paths. Raises InputError for bad input.
    """
    import cv2
    from pathlib import Path
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    from mitsuface.imageio import save_png_srgb8
    img = load_rgb8(image_path)
    prior = None
    if prior_png is not None:
        pp = Path(prior_png)
        prior = cv2.imread(str(pp), cv2.IMREAD_UNCHANGED) if pp.is_file() else None
        if prior is None or prior.ndim != 2 or prior.dtype != np.uint8:
            raise InputError(f"--prior '{pp}': missing, unreadable or not an 8-bit label PNG")
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise InputError(f"--out '{out}': expected a .png file")
    seg = segment_face(img, detect_landmarks(img), prior)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), seg):
        raise InputError(f"--out '{out}': cannot write")
    written = [out]
    if colour:
        written.append(save_png_srgb8(out.with_name(out.stem + "_colour.png"), colourise(seg, img)))
    return written
