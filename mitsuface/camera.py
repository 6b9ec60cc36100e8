"""Pinhole camera: intrinsics K, image size, world→camera extrinsics (R, t).

Conventions
-----------
The project-wide conventions (every module follows these):

* **World**: metres, right-handed, +Y up, the face looks along +Z, head centre near the origin.
  "Left" is the subject's left = +X.
* **Camera (OpenCV)**: x right, y down, z forward (into the scene). A world point X maps to
  camera coordinates ``X_c = R X + t``; the camera centre is ``C = -Rᵀ t``.
* **Pixels (OpenCV)**: ``(u, v) = (fx X_c/Z_c + cx, fy Y_c/Z_c + cy)``; u grows right, v grows
  down, and the **centre** of the top-left pixel is (0, 0), so the image spans
  [-0.5, W-0.5] × [-0.5, H-0.5]. Pixel row ``v`` is image array row ``v`` (top row first).
* **Mitsuba's film** puts pixel centres at ``i + 0.5`` with the film's top-left corner at 0:
  Mitsuba film position ``p = (u + 0.5, v + 0.5)`` (normalised: ``p / (W, H)``).
* **Mitsuba's camera frame** is +Z forward, +Y up, +X left, i.e. ``diag(-1, -1, 1)`` times the
  OpenCV camera frame. :meth:`Camera.mitsuba_to_world` returns the perspective sensor's
  ``to_world`` = [Rᵀ | C] · diag(-1, -1, 1, 1).
* Mitsuba's ``perspective`` sensor has square pixels (fx = fy) and takes the principal point as
  ``principal_point_offset_{x,y}`` in film fractions: ``ppo_x = (W/2 - 0.5 - cx) / W``,
  ``ppo_y = (H/2 - 0.5 - cy) / H`` (tests/test_camera.py checks this against ``sample_ray``).
* Units: K in pixels, t in metres, angles in degrees at the API.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np


def _vec3(x, who: str) -> np.ndarray:
    a = np.asarray(x, np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{who}: expected a finite 3-vector, got {np.asarray(x).shape}")
    return a


def _intrinsics(f: float, width: int, height: int) -> np.ndarray:
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera (OpenCV convention, see module docstring).

    K:      (3, 3) float64 intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
    width:  image width in pixels; height: image height in pixels.
    R:      (3, 3) float64 rotation world → camera (rows = camera x, y, z axes in world).
    t:      (3,) float64 translation world → camera, metres.
    """

    K: np.ndarray
    width: int
    height: int
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self):
        K = np.asarray(self.K, np.float64)
        R = np.asarray(self.R, np.float64)
        t = np.asarray(self.t, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"Camera: expected finite (3, 3) intrinsics K, got {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"Camera: focal lengths must be > 0 px, got fx={K[0, 0]}, fy={K[1, 1]}")
        if K[0, 1] != 0 or np.any(K[2] != (0, 0, 1)) or K[1, 0] != 0:
            raise ValueError(f"Camera: K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"Camera: {name} must be a positive integer, got {v!r}")
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"Camera: expected finite (3, 3) rotation R, got {R.shape}")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
            raise ValueError("Camera: R must be a rotation (orthonormal, det +1)")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"Camera: expected finite (3,) translation t, got {t.shape}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int, R=None, t=None) -> "Camera":
        """Square pixels, horizontal field of view ``fov_deg``, principal point at the image centre."""
        if not 0 < fov_deg < 180:
            raise ValueError(f"Camera.from_fov(): fov must be in (0, 180) degrees, got {fov_deg}")
        f = width / (2 * np.tan(np.radians(fov_deg) / 2))
        return cls(_intrinsics(f, width, height), width, height,
                   np.eye(3) if R is None else R, np.zeros(3) if t is None else t)

    @classmethod
    def from_focal_mm(cls, focal_mm: float, sensor_width_mm: float, width: int, height: int,
                      R=None, t=None) -> "Camera":
        """From lens focal length and sensor width (mm, e.g. EXIF): fx = focal_mm / sensor_width_mm · W."""
        if focal_mm <= 0 or sensor_width_mm <= 0:
            raise ValueError(f"Camera.from_focal_mm(): focal and sensor width must be > 0 mm, "
                             f"got {focal_mm}, {sensor_width_mm}")
        f = focal_mm / sensor_width_mm * width
        return cls(_intrinsics(f, width, height), width, height,
                   np.eye(3) if R is None else R, np.zeros(3) if t is None else t)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), *, fov_deg: float = 30.0,
                width: int = 512, height: int = 512) -> "Camera":
        """Camera at ``eye`` (world, metres) looking at ``target``; ``up`` appears up in the image."""
        eye, target, up = _vec3(eye, "look_at() eye"), _vec3(target, "look_at() target"), _vec3(up, "look_at() up")
        z = target - eye
        if np.linalg.norm(z) < 1e-12:
            raise ValueError("Camera.look_at(): eye and target coincide")
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-9:
            raise ValueError("Camera.look_at(): up is parallel to the viewing direction")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # image down
        R = np.stack([x, y, z])
        return cls.from_fov(fov_deg, width, height, R=R, t=-R @ eye)

    @classmethod
    def orbit(cls, yaw_deg: float, pitch_deg: float, distance: float, *, target=(0.0, 0.0, 0.0),
              fov_deg: float = 30.0, width: int = 512, height: int = 512) -> "Camera":
        """Camera on a sphere around ``target`` (the head), looking at it, world +Y up in the image.

        yaw 0, pitch 0: in front of the face on +Z. Positive yaw moves the camera towards the
        subject's left (+X); positive pitch moves it up (looking down).
        eye = target + distance · (sin yaw cos pitch, sin pitch, cos yaw cos pitch).
        """
        if distance <= 0:
            raise ValueError(f"Camera.orbit(): distance must be > 0 m, got {distance}")
        if not -90 < pitch_deg < 90:
            raise ValueError(f"Camera.orbit(): pitch must be in (-90, 90) degrees, got {pitch_deg}")
        yw, pt = np.radians(yaw_deg), np.radians(pitch_deg)
        target = _vec3(target, "orbit() target")
        eye = target + distance * np.array([np.sin(yw) * np.cos(pt), np.sin(pt), np.cos(yw) * np.cos(pt)])
        return cls.look_at(eye, target, (0.0, 1.0, 0.0), fov_deg=fov_deg, width=width, height=height)

    # ------------------------------------------------------------------ properties
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def center(self) -> np.ndarray:
        """Camera centre C = -Rᵀ t, (3,) world, metres."""
        return -self.R.T @ self.t

    # ------------------------------------------------------------------ geometry
    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) metres → OpenCV camera coordinates (N, 3) metres."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"Camera.to_camera(): expected (N, 3) points, got {p.shape}")
        return p @ self.R.T + self.t

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) metres → pixels (N, 2) float64 (u, v), OpenCV pixel centres.

        Points behind the camera (Z_c <= 0) project to NaN.
        """
        pc = self.to_camera(points)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv

    def pixel_rays(self, pixels: np.ndarray | None = None):
        """Rays through pixel positions (N, 2) (default: all pixel centres, row-major).

        Returns ``(origins (N, 3), directions (N, 3))`` world, directions unit length.
        """
        if pixels is None:
            v, u = np.mgrid[0:self.height, 0:self.width]
            pixels = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        px = np.asarray(pixels, np.float64)
        if px.ndim != 2 or px.shape[1] != 2:
            raise ValueError(f"Camera.pixel_rays(): expected (N, 2) pixels, got {px.shape}")
        dc = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy,
                       np.ones(len(px))], axis=1)
        d = dc @ self.R  # = (Rᵀ dc)ᵀ
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center, d.shape).copy(), d

    # ------------------------------------------------------------------ Mitsuba
    def mitsuba_to_world(self) -> np.ndarray:
        """(4, 4) camera-to-world of Mitsuba's perspective sensor (its +X left, +Y up, +Z forward)."""
        M = np.eye(4)
        M[:3, :3] = self.R.T @ np.diag([-1.0, -1.0, 1.0])
        M[:3, 3] = self.center
        return M

    def mitsuba_fov_x(self) -> float:
        """Horizontal field of view in degrees (``fov_axis='x'``); requires square pixels."""
        if abs(self.fx - self.fy) > 1e-6 * self.fx:
            raise ValueError(f"Camera: Mitsuba's perspective sensor needs fx == fy, got {self.fx}, {self.fy}")
        return float(np.degrees(2 * np.arctan(self.width / (2 * self.fx))))

    def mitsuba_principal_point_offset(self) -> tuple[float, float]:
        """(ppo_x, ppo_y) film fractions for Mitsuba's ``principal_point_offset_{x,y}``."""
        return ((self.width / 2 - 0.5 - self.cx) / self.width,
                (self.height / 2 - 0.5 - self.cy) / self.height)

    # ------------------------------------------------------------------ I/O
    def to_json(self) -> str:
        return json.dumps({"K": self.K.tolist(), "width": self.width, "height": self.height,
                           "R": self.R.tolist(), "t": self.t.tolist()})

    @classmethod
    def from_json(cls, text) -> "Camera":
        """From :meth:`to_json` output (a str) or the equivalent dict."""
        try:
            d = json.loads(text) if isinstance(text, (str, bytes)) else dict(text)
            return cls(np.array(d["K"], np.float64), d["width"], d["height"],
                       np.array(d["R"], np.float64), np.array(d["t"], np.float64))
        except (KeyError, TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f"Camera.from_json(): expected keys K, width, height, R, t ({exc})") from None
