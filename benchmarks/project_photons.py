"""Benchmark of §4.2 photon projection (mitsuface.project_photons).

* time (median / min / max of REPS after one warm-up) and peak RSS of one projection of a
  1024 px photo into a 2048² texture (and 4096² once, if --big), with the UV raster cached
  (every view after a head's first), and the first view (raster computed) once;
* round trip on 3 synthetic subjects at 512 px (exact ambient image → texture 1024² → ambient
  render, PSNR over face pixels against the ambient render of the truth albedo), p = 4;
* silhouette band (skin texels seen at > 72.5°) RMSE of the texture, photo 1 px misaligned,
  p = 4 vs p = 0.
Writes benchmarks/results/project_photons.json.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from common import machine, peak_rss_mib, write_json  # noqa: E402
from test_project_photons import FACE_REGIONS, albedo_image, psnr  # noqa: E402

from mitsuface.camera import Camera  # noqa: E402
from mitsuface.imageio import srgb_encode  # noqa: E402
from mitsuface.project_photons import (_UV_RASTER_CACHE, project_photons, uv_rasterize,  # noqa: E402
                                       visible_texels)
from mitsuface.render import render  # noqa: E402
from mitsuface.scene import vertex_normals  # noqa: E402
from mitsuface.synth import make_subject, view_camera  # noqa: E402
from mitsuface.template import load_template  # noqa: E402


def timed(fn, reps):
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(ts)), "min_s": float(min(ts)), "max_s": float(max(ts)), "reps": reps}


def band_errors(t, s, cam, tex_size, prev):
    K = cam.K.copy()
    K[0, 2] += 1.0
    img, _ = albedo_image(s.mesh, s.albedo, Camera(K, cam.width, cam.height, cam.R, cam.t))
    face, bary = uv_rasterize(s.mesh, tex_size)
    f, b = face.reshape(-1), bary.reshape(-1, 3)
    idx = np.nonzero(f >= 0)[0]
    vis = visible_texels(s.mesh, cam, f[idx], b[idx])
    ti = idx[vis["index"]]
    n = np.einsum("nk,nkj->nj", b[ti], vertex_normals(s.mesh.vertices, s.mesh.faces)[s.mesh.faces[f[ti]]])
    r = vis["position"] - cam.center
    cos = -np.einsum("ij,ij->i", n / np.linalg.norm(n, axis=1, keepdims=True), r / np.linalg.norm(r, axis=1, keepdims=True))
    skin = np.isin(s.uv_regions.reshape(-1)[ti], [t.region_id(x) for x in ("skin", "neck", "ears")])
    band = ti[(cos < 0.3) & skin]
    out = {"band_texels": int(len(band))}
    for p in (4.0, 0.0):
        tex, _ = project_photons(img, s.mesh, cam, tex_size, prev, p=p)
        d = srgb_encode(tex.reshape(-1, 3)[band]) - srgb_encode(s.albedo.reshape(-1, 3)[band])
        out[f"rmse_p{p:g}"] = float(np.sqrt(np.mean(d ** 2)))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--big", action="store_true", help="also time a 4096² texture once")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "project_photons.json"))
    a = ap.parse_args()
    t = load_template("makehuman")
    import os
    res = {"machine": machine(), "load_average_start": os.getloadavg(), "method": "3-D kNN gather (k=8), Gaussian σ = pixel footprint, "
           "falloff p=4 with prior ε0=0.001 on the previous texture"}
    s = make_subject(t, 1, albedo_size=1024)
    _, cam = view_camera("front", 1, 1024)
    img, _ = albedo_image(s.mesh, s.albedo, cam)
    timing = {"photo_px": 1024}
    for T in (2048,) + ((4096,) if a.big else ()):
        reps = a.reps if T == 2048 else 1
        project_photons(img, s.mesh, cam, 64, p=4.0)            # JIT / scene warm-up
        _UV_RASTER_CACHE.clear()           # first view of a head: the UV raster is computed
        t0 = time.perf_counter()
        project_photons(img, s.mesh, cam, T, p=4.0)
        cold = time.perf_counter() - t0
        # every later view / refinement step of the same head reuses it (uv_raster_cached)
        timing[f"texture_{T}"] = timed(lambda: project_photons(img, s.mesh, cam, T, p=4.0), reps)
        timing[f"texture_{T}"]["first_view_s"] = cold
        timing[f"texture_{T}"]["peak_rss_mib_so_far"] = peak_rss_mib()
        print(T, timing[f"texture_{T}"], flush=True)
    res["timing"] = timing
    rt = []
    for seed in (1, 2, 3):
        s = make_subject(t, seed, albedo_size=1024)
        _, cam = view_camera("front", seed, 512)
        img, rc = albedo_image(s.mesh, s.albedo, cam)
        prev = np.broadcast_to(np.median(s.albedo.reshape(-1, 3), 0), (1024, 1024, 3)).astype(np.float32).copy()
        tex, cov = project_photons(img, s.mesh, cam, 1024, prev, p=4.0)
        want = render(s.mesh, s.albedo, cam, "ambient", spp=16)
        got = render(s.mesh, tex, cam, "ambient", spp=16)
        face_px = rc["mask"] & np.isin(t.region[rc["face_id"].clip(0)], [t.region_id(r) for r in FACE_REGIONS])
        row = {"seed": seed, "photo_px": 512, "texture": 1024,
               "round_trip_psnr_face_db": psnr(got[face_px], want[face_px]),
               "round_trip_psnr_head_db": psnr(got[rc["mask"]], want[rc["mask"]]),
               "covered_texels": int((cov > 0.5).sum())}
        row.update(band_errors(t, s, cam, 1024, prev))
        print(row, flush=True)
        rt.append(row)
    res["round_trip"] = rt
    res["peak_rss_mib"] = peak_rss_mib()
    res["load_average_end"] = os.getloadavg()
    write_json(a.out, res)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
