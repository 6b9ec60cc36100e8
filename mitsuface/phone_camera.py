"""Simulated phone camera: linear scene radiance → the 8-bit sRGB image a phone would save.

Stages, in the order light meets them (each a small pure function, composed by
:func:`phone_photo`):

1. :func:`expose` — exposure scale ``k_exp`` and white-balance error (per-channel gains
   ``g_c`` within ±5 %): ``x_c ← k_exp · g_c · x_c``.
2. :func:`blur_optics` — lens/demosaic softness, isotropic Gaussian, σ ≈ 0.5–0.8 px.
3. :func:`add_sensor_noise` — Poisson–Gaussian noise in linear units: with ``n_sat`` photo-
   electrons at signal 1, ``x ← Poisson(n_sat · x)/n_sat + N(0, σ_read²)``, so the variance
   ``x/n_sat + σ_read²`` grows with the signal; then clipped to [0, 1] (sensor saturation).
4. :func:`tone_curve` — sRGB OETF followed by a mild S-curve
   ``y ← (1 − a)·s + a·(3s² − 2s³)`` (``a`` ≈ 0.1–0.3; fixes 0, ½ and 1, monotone).
5. :func:`quantise` — round to 8 bits.

:func:`encode_jpeg` / :func:`decode_jpeg` turn the result into the bytes a phone would upload.
Images are (H, W, 3) RGB, top row first; linear input is float, relative to sensor white = 1.
"""
from __future__ import annotations

import cv2
import numpy as np

from mitsuface.errors import InputError

#: Keys ``params`` may override in :func:`phone_photo`.
PARAM_KEYS = ("exposure_scale", "wb_gains", "blur_sigma_px", "photons_at_white",
              "read_noise", "s_curve")


def draw_camera_params(seed: int, params=None) -> dict:
    """Per-shot camera parameters (JSON-serialisable), seeded; ``params`` overrides any key."""
    params = dict(params or {})
    unknown = sorted(set(params) - set(PARAM_KEYS))
    if unknown:
        raise InputError(f"phone_photo(): unknown params {unknown}; known: {', '.join(PARAM_KEYS)}")
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 7001])))
    drawn = {
        "exposure_scale": float(2.0 ** rng.uniform(-0.12, 0.12)),
        "wb_gains": [float(g) for g in rng.uniform(0.95, 1.05, 3)],
        "blur_sigma_px": float(rng.uniform(0.5, 0.8)),
        "photons_at_white": float(np.exp(rng.uniform(np.log(800.0), np.log(4000.0)))),
        "read_noise": float(rng.uniform(0.001, 0.003)),
        "s_curve": float(rng.uniform(0.1, 0.3)),
    }
    drawn.update(params)
    gains = np.asarray(drawn["wb_gains"], np.float64)
    if gains.shape != (3,):
        raise InputError(f"phone_photo(): wb_gains must be 3 numbers, got {gains.shape}")
    drawn["wb_gains"] = [float(g) for g in gains]
    for key in PARAM_KEYS[2:]:
        drawn[key] = float(drawn[key])
    drawn["exposure_scale"] = float(drawn["exposure_scale"])
    if drawn["photons_at_white"] <= 0:
        raise InputError("phone_photo(): photons_at_white must be > 0")
    drawn["seed"] = int(seed)
    return drawn


def expose(linear: np.ndarray, p: dict) -> np.ndarray:
    """(H, W, 3) linear → (H, W, 3) float32 linear scaled by exposure × white-balance gains."""
    g = np.float32(p["exposure_scale"]) * np.asarray(p["wb_gains"], np.float32)
    return (linear.astype(np.float32) * g).astype(np.float32)


def blur_optics(linear: np.ndarray, p: dict) -> np.ndarray:
    """Isotropic Gaussian blur of σ = p["blur_sigma_px"] pixels (no-op for σ ≤ 0)."""
    s = p["blur_sigma_px"]
    if s <= 0:
        return linear
    return cv2.GaussianBlur(linear, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_REFLECT)


def add_sensor_noise(linear: np.ndarray, p: dict, rng: np.random.Generator) -> np.ndarray:
    """Poisson–Gaussian sensor noise in linear units, then clip to [0, 1] (float32)."""
    n = p["photons_at_white"]
    x = np.clip(linear, 0.0, None).astype(np.float64)
    shot = rng.poisson(x * n) / n
    read = rng.normal(0.0, p["read_noise"], x.shape)
    return np.clip(shot + read, 0.0, 1.0).astype(np.float32)


def tone_curve(linear: np.ndarray, p: dict) -> np.ndarray:
    """Linear [0, 1] → display-referred [0, 1]: sRGB OETF, then the S-curve of strength a."""
    x = np.clip(linear, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
    a = p["s_curve"]
    return ((1.0 - a) * s + a * (3.0 * s * s - 2.0 * s ** 3)).astype(np.float32)


def quantise(display: np.ndarray) -> np.ndarray:
    """[0, 1] float → uint8 (round half up)."""
    return np.clip(np.floor(display * 255.0 + 0.5), 0, 255).astype(np.uint8)


def phone_photo(linear: np.ndarray, seed: int, params=None):
    """Simulate a phone shot of a linear-RGB image (module docstring, stages 1–5).

    linear: (H, W, 3) float linear RGB, sensor white = 1 (values above 1 clip).
    seed:   shot seed; same seed → identical output.
    params: optional overrides, keys in :data:`PARAM_KEYS`.
    Returns ``(image, params)``: (H, W, 3) uint8 sRGB and the JSON-serialisable parameters used.
    """
    linear = np.asarray(linear)
    if linear.ndim != 3 or linear.shape[2] != 3 or linear.shape[0] == 0 or linear.shape[1] == 0:
        raise InputError(f"phone_photo(): expected (H, W, 3) linear RGB, got {linear.shape}")
    if not np.issubdtype(linear.dtype, np.floating):
        raise InputError(f"phone_photo(): expected float linear RGB, got {linear.dtype}")
    p = draw_camera_params(seed, params)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 7002])))
    x = blur_optics(expose(linear, p), p)
    x = add_sensor_noise(x, p, rng)
    return quantise(tone_curve(x, p)), p


def encode_jpeg(img_uint8: np.ndarray, quality: int = 92) -> bytes:
    """(H, W, 3) uint8 RGB → JPEG bytes (OpenCV, converted to its BGR order)."""
    img = np.asarray(img_uint8)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or 0 in img.shape:
        raise InputError(f"encode_jpeg(): expected (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    if not 1 <= int(quality) <= 100:
        raise InputError(f"encode_jpeg(): quality must be 1–100, got {quality}")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise InputError("encode_jpeg(): OpenCV could not encode the image")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes → (H, W, 3) uint8 RGB."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise InputError("decode_jpeg(): data is empty or not a decodable image")
    return np.ascontiguousarray(img[..., ::-1])
