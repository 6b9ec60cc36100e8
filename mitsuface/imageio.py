"""Image files: linear float32 RGB in memory; sRGB 8-bit PNG/JPEG and linear EXR on disk.

``load_image`` fails with one line naming the file for missing, empty, corrupt or unreadable
files (:class:`mitsuface.errors.InputError`). Writes are atomic (temp file + rename), so a
failed write never leaves a half-written or clobbered output.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from mitsuface.errors import InputError


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] → sRGB-encoded [0, 1] (IEC 61966-2-1), values clipped to [0, 1]."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded [0, 1] → linear [0, 1]."""
    x = np.asarray(encoded, np.float64)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def _check_rgb(img, who: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None].repeat(3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{who}: expected an (H, W, 3) linear RGB image, got {a.shape}")
    return a


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give files the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def linear_to_srgb8(linear_rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear RGB → (H, W, 3) uint8 sRGB."""
    a = _check_rgb(linear_rgb, "linear_to_srgb8()")
    return np.round(srgb_encode(a) * 255.0).astype(np.uint8)


def save_png_srgb8(path, srgb8: np.ndarray) -> Path:
    """Save an (H, W, 3) uint8 sRGB image (already encoded) as PNG (atomic). Returns the path."""
    import cv2

    path = Path(path)
    a = np.asarray(srgb8)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"save_png_srgb8('{path}'): expected (H, W, 3) uint8, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a[..., ::-1]))
    if not ok:
        raise OSError(f"save_png(): could not encode '{path}'")
    _atomic_write(path, buf.tobytes())
    return path


def save_png(path, linear_rgb: np.ndarray) -> Path:
    """Save (H, W, 3) linear RGB as an sRGB-encoded 8-bit PNG (atomic). Returns the path."""
    return save_png_srgb8(path, linear_to_srgb8(linear_rgb))


def save_exr(path, linear: np.ndarray) -> Path:
    """Save (H, W, 3) linear float RGB as a float32 ZIP-compressed EXR (atomic). Returns the path."""
    import OpenEXR

    path = Path(path)
    a = np.ascontiguousarray(_check_rgb(linear, f"save_exr('{path}')").astype(np.float32))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".exr")
    os.close(fd)
    try:
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"RGB": a}) as f:
            f.write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _load_exr(path: Path) -> np.ndarray:
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            a = ch["RGB"].pixels
        elif "RGBA" in ch:
            a = ch["RGBA"].pixels[..., :3]
        elif "Y" in ch:
            a = ch["Y"].pixels[..., None].repeat(3, axis=2)
        else:
            raise InputError(f"load_image(): '{path}' has no RGB or Y channels (found {', '.join(ch)})")
    return np.asarray(a, np.float32)


def load_image(path) -> np.ndarray:
    """Load an image as (H, W, 3) float32 linear RGB.

    EXR (OpenEXR) is taken as linear; PNG/JPEG/TIFF (OpenCV) as sRGB 8/16-bit and decoded.
    Raises InputError (one line, naming the file) if missing, empty, corrupt or unreadable.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"load_image(): '{path}' does not exist or is not a file")
    if path.stat().st_size == 0:
        raise InputError(f"load_image(): '{path}' is empty (0 bytes)")
    if path.suffix.lower() == ".exr":
        try:
            a = _load_exr(path)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"load_image(): '{path}' is not a readable EXR ({str(exc).splitlines()[0][:120]})") from None
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.size == 0:
            raise InputError(f"load_image(): '{path}' is corrupt or not an image OpenCV can read")
        if raw.ndim == 3 and raw.shape[2] == 4:
            raw = raw[..., :3]
        if raw.ndim == 3:
            raw = raw[..., ::-1]
        scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(raw.dtype)
        if scale is None:
            a = raw.astype(np.float32)
        else:
            a = srgb_decode(raw / scale).astype(np.float32)
    a = _check_rgb(a, f"load_image('{path}')")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise InputError(f"load_image(): '{path}' is 0x0")
    return np.ascontiguousarray(a, dtype=np.float32)
