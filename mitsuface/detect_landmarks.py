"""2-D face landmarks with MediaPipe's FaceLandmarker (478 points), offline, and their template points.

§4.1 aligns the template to the photos with a landmark loss; this module provides both sides:

* :func:`detect_landmarks` — the 478 MediaPipe FaceLandmarker points (468 face mesh + 10 iris) of
  the most prominent face in one photo, Tasks API, IMAGE running mode, CPU. The model is the
  pinned ``face_landmarker.task`` (:func:`mitsuface.assets.landmarker_model`, no network at run
  time) or a user ``.task`` file. The detector is created once per process and model.
* :func:`template_landmark_points` — where those landmarks sit on the template surface: the
  correspondence "hand-labelled once per tracker" in the paper, made automatically by
  ``tools/make_template_landmarks.py`` and shipped as ``mitsuface/data/landmarks_<template>_mediapipe.json``
  (landmark index → face id + barycentrics).

Pixel convention. MediaPipe returns normalised coordinates in which ``x · W`` measures from the
*left edge* of the image (the image spans [0, 1]); our OpenCV convention (:mod:`mitsuface.camera`)
puts the *centre* of the top-left pixel at 0, so ``u = x · W - 0.5``, ``v = y · H - 0.5``.
MediaPipe's ``z`` is a relative depth on roughly the scale of ``x``; it is stored as ``z · W``
(pixels, smaller = closer). Images are read with EXIF orientation applied, so landmarks refer to
the upright image that a viewer shows.
"""
from __future__ import annotations

import atexit
import json
import os
import sys
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import numpy as np

from mitsuface.errors import InputError, SetupError
from mitsuface.types import Landmarks

N_LANDMARKS = 478
TRACKER = "mediapipe_face_landmarker_478"
#: A few MediaPipe indices with an anatomical meaning (subject's left = image right in a frontal photo).
NOSE_TIP, MOUTH_CORNER_RIGHT, MOUTH_CORNER_LEFT = 1, 61, 291
IRIS_CENTER_RIGHT, IRIS_CENTER_LEFT = 468, 473

_DETECTORS: dict = {}


@contextmanager
def _quiet_native_stderr():
    """Silence MediaPipe's C++ log lines (glog/TFLite INFO and WARNING, written to fd 2 while a
    detector is created and first used); Python exceptions still carry their messages."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def load_rgb8(path) -> np.ndarray:
    """Read a photo as (H, W, 3) uint8 sRGB, EXIF orientation applied, grey/alpha/16-bit handled.

    Raises InputError naming the file when it is missing, empty, corrupt or not an image.
    """
    import cv2
    path = Path(path)
    if not path.is_file():
        raise InputError(f"'{path}': image file not found")
    if path.stat().st_size == 0:
        raise InputError(f"'{path}': image file is empty (0 bytes)")
    # IMREAD_COLOR applies the EXIF orientation tag and converts grey/alpha/16-bit to 8-bit BGR.
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise InputError(f"'{path}': corrupt or not an image OpenCV can read")
    return np.ascontiguousarray(bgr[..., ::-1])


def as_rgb8(image, who: str = "detect_landmarks()") -> np.ndarray:
    """(H, W) or (H, W, 3|4) uint8 array → contiguous (H, W, 3) uint8 RGB; else InputError."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise InputError(f"{who}: expected a uint8 sRGB image, got dtype {a.dtype} "
                         "(convert linear float images with mitsuface.imageio.linear_to_srgb8)")
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError(f"{who}: expected an (H, W, 3) RGB image, got shape {a.shape}")
    return np.ascontiguousarray(a[..., :3])


def _model_path(model) -> Path:
    if model is None:
        from mitsuface.assets import landmarker_model
        return landmarker_model()
    path = Path(model)
    if not path.is_file():
        raise InputError(f"--model '{path}': landmarker model file not found")
    if path.stat().st_size == 0:
        raise InputError(f"--model '{path}': landmarker model file is empty")
    return path.resolve()


def _detector(model_path: Path):
    """The FaceLandmarker for ``model_path``, created once per process (closed at exit)."""
    key = str(model_path)
    if key not in _DETECTORS:
        try:
            from mediapipe.tasks.python import BaseOptions, vision
        except ImportError as exc:
            raise SetupError(f"mediapipe is not installed ({exc}); run 'make setup'") from None
        opts = vision.FaceLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=key),
            running_mode=vision.RunningMode.IMAGE, num_faces=1,
            output_face_blendshapes=False, output_facial_transformation_matrixes=False)
        try:
            with _quiet_native_stderr():
                _DETECTORS[key] = vision.FaceLandmarker.create_from_options(opts)
        except Exception as exc:  # mediapipe raises RuntimeError/ValueError for a bad .task
            msg = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
            raise InputError(f"--model '{model_path}': not a usable FaceLandmarker .task ({msg})") from None
        if len(_DETECTORS) == 1:
            _register_close()
    return _DETECTORS[key]


def _register_close() -> None:
    """Close the detectors before concurrent.futures shuts its pools down (threading's exit
    hooks run in reverse order of registration, so registering after mediapipe's import runs first)."""
    import threading
    try:
        threading._register_atexit(_close_detectors)
    except (AttributeError, RuntimeError):
        atexit.register(_close_detectors)


def _close_detectors() -> None:
    # MediaPipe closes through a thread pool, which is shut down before plain atexit handlers
    # run; without this its FaceLandmarker.__del__ prints a traceback at interpreter exit.
    while _DETECTORS:
        try:
            _DETECTORS.popitem()[1].close()
        except Exception:
            pass


#: MediaPipe face-oval contour (ordered landmark ids), the outline :func:`landmark_face_px` measures.
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400,
             377, 152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67,
             109)
#: Landmarks are detected with the face at most this size (√ of the face-oval area, px): a
#: larger photo is first reduced (area average) to it and the landmarks scaled back. MediaPipe
#: resamples its face crop to the model's 256² input without a low-pass filter; on a large
#: face that samples the path-traced pixel noise and fine detail, and its inner lip contour
#: opens: seeds 1–8, frontal, ambient 16 spp, landmark 13–14 gap in units of √(face area):
#: mean 0.0072 at 512² (√oval 245–296 px), 0.0090 at 1024² (larger for 6 of the 8), 0.0075
#: on the 1024² photo reduced to 512² (subject 1, closed mouth: 2.4 px at 512², 7.6 px at
#: 1024², a 7-px false ``inner_mouth`` that merge_thin_mouth's 5 px does not remove; 2.5 px
#: ×2 after the reduction). 320 = the top of the 512² range the segmentation was developed
#: on, so 512² captures are detected as they are.
LANDMARK_FACE_PX = 320.0


def landmark_face_px(lm: Landmarks) -> float:
    """√(area of the MediaPipe face oval) of ``lm``, px (the face size the landmarker saw)."""
    import cv2
    return float(np.sqrt(abs(cv2.contourArea(np.asarray(lm.xy[list(FACE_OVAL)], np.float32)))))


def detect_at_face_size(image_rgb8: np.ndarray, face_px: float, mirror: bool = False,
                        max_face_px: float = LANDMARK_FACE_PX, model=None) -> Landmarks | None:
    """MediaPipe landmarks of ``image_rgb8`` with the face reduced to ≤ ``max_face_px`` (None if no face).

    face_px: the face size √(oval area) in ``image_rgb8``, px (:func:`landmark_face_px` of a
    first detection). When larger than ``max_face_px`` the image is reduced by
    f = max_face_px / face_px (``cv2.INTER_AREA``) before detection and the landmarks mapped
    back: u = (u_f + ½) / f − ½ (pixel centres), z = z_f / f; else detected as it is.
    ``mirror``: detect on the mirror image (x not mapped back; see
    :func:`mitsuface.segment_face.mirror_landmarks`). model: as for :func:`detect_landmarks`.
    Returns :class:`Landmarks` on the (H, W) grid of ``image_rgb8``.
    """
    import cv2
    img = as_rgb8(image_rgb8, "detect_at_face_size()")
    if mirror:
        img = np.ascontiguousarray(img[:, ::-1])
    h, w = img.shape[:2]
    f = max_face_px / face_px if face_px > 0 else 1.0
    if f >= 1.0:
        return _detect(img, model)
    small = cv2.resize(img, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA)
    lm = _detect(small, model)
    if lm is None:
        return None
    fx, fy = small.shape[1] / w, small.shape[0] / h
    xy = np.stack([(lm.xy[:, 0] + 0.5) / fx - 0.5, (lm.xy[:, 1] + 0.5) / fy - 0.5], axis=1)
    return Landmarks(xy=xy, z=lm.z / fx, width=w, height=h, tracker=lm.tracker)


def detect_landmarks(image, model=None, max_face_px: float | None = LANDMARK_FACE_PX) -> Landmarks | None:
    """The 478 FaceLandmarker landmarks of the most prominent face, or None if no face is found.

    image: (H, W, 3) uint8 sRGB array (or (H, W) grey), or a path to a photo (EXIF-rotated
           JPEGs, grey and 16-bit PNGs are fine).
    model: None (the pinned ``face_landmarker.task``) or a path to a FaceLandmarker ``.task``.
    max_face_px: when the face found is larger than this (√ face-oval area, px;
           :data:`LANDMARK_FACE_PX`), the landmarks are detected again on the photo reduced to
           that face size and mapped back (:func:`detect_at_face_size`), so that they do not
           depend on the photo's resolution; None: as detected on the photo as it is.
    Returns :class:`Landmarks` with ``xy`` (478, 2) OpenCV pixels (u = x·W - 0.5, see the module
    docstring) and ``z`` (478,) pixels. Raises InputError naming the file for unreadable input.
    """
    if isinstance(image, (str, os.PathLike)):
        rgb = load_rgb8(image)
    else:
        rgb = as_rgb8(image)
    lm = _detect(rgb, model)
    if lm is None or max_face_px is None:
        return lm
    face_px = landmark_face_px(lm)
    if face_px <= max_face_px:
        return lm
    small = detect_at_face_size(rgb, face_px, max_face_px=max_face_px, model=model)
    return small if small is not None and len(small.xy) >= 468 else lm


def _detect(rgb: np.ndarray, model=None) -> Landmarks | None:
    """One MediaPipe detection on (H, W, 3) uint8 RGB ``rgb`` as it is (None if no face)."""
    det = _detector(_model_path(model))
    import mediapipe as mp
    with _quiet_native_stderr():
        res = det.detect(mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb))
    if not res.face_landmarks:
        return None
    pts = res.face_landmarks[0]
    h, w = rgb.shape[:2]
    xyz = np.array([(p.x, p.y, p.z) for p in pts], np.float64)
    xy = np.stack([xyz[:, 0] * w - 0.5, xyz[:, 1] * h - 0.5], axis=1)
    return Landmarks(xy=xy, z=xyz[:, 2] * w, width=w, height=h, tracker=TRACKER)


def draw_landmarks(rgb8: np.ndarray, lm: Landmarks) -> np.ndarray:
    """Overlay: the landmarks as dots on a copy of (H, W, 3) uint8 RGB (iris centres in red)."""
    import cv2
    out = np.ascontiguousarray(as_rgb8(rgb8, "draw_landmarks()").copy())
    r = max(1, round(max(lm.width, lm.height) / 400))
    shift = 4  # cv2 fixed-point sub-pixel positions
    for i, (u, v) in enumerate(lm.xy):
        if not np.all(np.isfinite((u, v))):
            continue
        color = (255, 40, 40) if i in (IRIS_CENTER_RIGHT, IRIS_CENTER_LEFT) else (40, 255, 80)
        cv2.circle(out, (int(round(u * 16)), int(round(v * 16))), r * 16, color, -1,
                   cv2.LINE_AA, shift)
    return out


# ----------------------------------------------------------------- template correspondence
def correspondence_path(template_name: str) -> Path:
    return Path(__file__).parent / "data" / f"landmarks_{template_name}_mediapipe.json"


@lru_cache(maxsize=4)
def _load_correspondence(path: str) -> dict:
    try:
        d = json.loads(Path(path).read_text())
        return {"index": np.asarray(d["landmark_index"], np.int64),
                "face_id": np.asarray(d["face_id"], np.int64),
                "bary": np.asarray(d["bary"], np.float64), "n_faces": int(d["n_faces"])}
    except FileNotFoundError:
        raise InputError(f"no MediaPipe landmark correspondence at '{path}'; "
                         "run tools/make_template_landmarks.py") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"'{path}': corrupt landmark correspondence ({exc})") from None


def template_landmark_points(template, vertices=None):
    """MediaPipe landmarks on the template surface (§4.1 landmark correspondence).

    template: :class:`~mitsuface.types.Template` (its ``name`` selects the data file).
    vertices: (V, 3) deformed vertices of the same topology (default: the neutral mesh), metres.
    Returns ``(indices (L,) int64 MediaPipe landmark numbers, points (L, 3) float64 world metres)``
    with ``points = Σ_k bary[:, k] · vertices[faces[face_id, k]]``.
    """
    c = _load_correspondence(str(correspondence_path(template.name)))
    faces = template.mesh.faces
    if c["n_faces"] != len(faces):
        raise InputError(f"landmark correspondence for '{template.name}' was made for "
                         f"{c['n_faces']} faces, the template has {len(faces)}")
    v = template.mesh.vertices if vertices is None else np.asarray(vertices)
    if v.shape != template.mesh.vertices.shape:
        raise ValueError(f"template_landmark_points(): expected {template.mesh.vertices.shape} "
                         f"vertices, got {v.shape}")
    tri = v.astype(np.float64)[faces[c["face_id"]]]  # (L, 3, 3)
    return c["index"].copy(), np.einsum("lk,lkj->lj", c["bary"], tri)
