"""Small synthetic meshes and textures for the render tests (no template needed)."""
import numpy as np

from mitsuface.types import Mesh


def uv_sphere(n_lat: int = 10, n_lon: int = 12, radius: float = 0.1, center=(0.0, 0.0, 0.0)) -> Mesh:
    """Welded UV sphere, poles on ±Y, with a UV seam at the back (-Z); OBJ UV (v up).

    Faces: 2·n_lon·(n_lat - 1) triangles (10 × 11 → 198), CCW seen from outside.
    """
    verts = [(0.0, radius, 0.0)]
    for i in range(1, n_lat):
        th = np.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * np.pi * j / n_lon
            verts.append((radius * np.sin(th) * np.sin(ph), radius * np.cos(th), -radius * np.sin(th) * np.cos(ph)))
    verts.append((0.0, -radius, 0.0))
    V = np.array(verts) + np.asarray(center)
    uv = [(u / n_lon, 1 - i / n_lat) for i in range(n_lat + 1) for u in range(n_lon + 1)]
    uvi = lambda i, j: i * (n_lon + 1) + j  # noqa: E731
    vid = lambda i, j: 0 if i == 0 else (len(V) - 1 if i == n_lat else 1 + (i - 1) * n_lon + j % n_lon)  # noqa: E731
    F, FT = [], []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = (i, j), (i, j + 1), (i + 1, j), (i + 1, j + 1)
            for tri in ((a, c, d), (a, d, b)):
                ids = [vid(*q) for q in tri]
                if len(set(ids)) == 3:
                    F.append(ids)
                    FT.append([uvi(*q) for q in tri])
    F = np.array(F, np.int32)
    # orient CCW from outside
    v = V[F]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    flip = np.einsum("ij,ij->i", n, v.mean(1) - np.asarray(center)) < 0
    F[flip] = F[flip][:, ::-1]
    FT = np.array(FT, np.int32)
    FT[flip] = FT[flip][:, ::-1]
    return Mesh(V.astype(np.float32), F, np.array(uv, np.float32), FT)


def checker(n: int = 64, squares: int = 8) -> np.ndarray:
    """(n, n, 3) linear RGB checker, two distinct colours."""
    r, c = np.mgrid[0:n, 0:n] * squares // n
    m = ((r + c) % 2).astype(np.float32)[..., None]
    return (m * np.array([0.9, 0.7, 0.3]) + (1 - m) * np.array([0.1, 0.2, 0.6])).astype(np.float32)


def quad(size: float = 0.2, z: float = 0.0) -> Mesh:
    """Square in the plane Z = z facing +Z, UV (0,0) bottom-left (-X, -Y), (1,1) top-right."""
    s = size / 2
    V = np.array([[-s, -s, z], [s, -s, z], [s, s, z], [-s, s, z]], np.float32)
    F = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    return Mesh(V, F, uv, F.copy())
