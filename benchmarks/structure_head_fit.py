"""Diagnostic (session 25): place the aligned head against its bundled cameras by fitting the
head's identity weights to the bundle's triangulated structure, and see whether the cameras
get closer to the truth relative to the fitted head (issue 4's camera-centre target).

    .venv/bin/python benchmarks/structure_head_fit.py --seeds 100-109 \
        --align 'runs/bench/align1024/seed{seed:04d}' \
        --capture 'runs/bench/refine_captures/seed{seed:04d}_1024' \
        --work runs/bench/structure_head_fit --out runs/bench/structure_head_fit.json

Per seed, on a finished ``mitsuface align`` run (its ``bundle.json`` views and final cameras):

1. The structure Y (P, 3) m: the L_xview pairs of the bundled views on the fitted head with
   those cameras (:func:`mitsuface.refine_run._xview_pairs` with :data:`mitsuface.pipeline.ALIGN_BUNDLE`
   at the bundle's 1024 px), each pair's triangulated points (cached in ``WORK/seedNNNN/structure.npz``).
2. The fit: the fitted head's ``--modes`` largest identity targets (metric scale included) plus a
   rigid placement (R, t), point-to-plane Gauss–Newton onto 30 000 of those points, the worst 10 %
   of the closest-point matches dropped, 12 steps, residual σ 0.3 mm. ``--prior step``:
   each step's weight change is damped by 1/σ_w² (Levenberg-style; the total change is free);
   ``--prior total``: a Gaussian prior of σ_w on the change from the aligned weights.
3. Two camera sets: ``fitted`` (the cameras relative to the structure-fitted head, with that
   head's identity) and ``carried`` (the aligned head kept, the cameras moved by the face-crop
   Umeyama map of the aligned head onto the structure-fitted one, the map the evaluation's
   vertex gauge uses), each written as an alignment run to ``WORK/seedNNNN/<variant>/`` and
   evaluated with ``mitsuface evaluate --run`` against the truth, plus the heads' face-crop
   scan-to-mesh error and the structure's own distance to the truth surface (through the
   front camera, and after a rigid ICP).

``--self-check``: the fit on exact points of a known head (:func:`self_check`).

Result (session 25, seeds 95, 100–109; README "Placing the head on the bundle's structure"):
the camera-centre medians at the front and left 45° fall, but two of eleven subjects' cameras end
5.7–8.6 mm further off, and the structure-fitted head is worse than the aligned one on 6 of 11
although the structure is closer to the truth than the aligned head on 10 of 11: not adopted.
No timing.
"""
import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VIEWS = ("front", "left45", "right45", "left90", "right90")


def structure(align: Path, capture: Path, cache: Path, t) -> np.ndarray:
    """Step 1 (module docstring): :func:`mitsuface.structure_fit.bundle_structure` on the fitted
    head; cached."""
    if cache.is_file():
        return np.load(cache)["Y"]
    from mitsuface.project_photons import fitted_head
    from mitsuface.structure_fit import bundle_structure
    Y = bundle_structure(align, capture, t, fitted_head(align, t))
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, Y=Y)
    return Y


def fit(t, w0: np.ndarray, scale: float, Y: np.ndarray, modes: int, sigma_w: float, prior: str,
        iters: int = 12, sigma_m: float = 0.3e-3, trim: float = 0.1, points: int = 30000):
    """Step 2: returns (w, R, t, log): structure ≈ R (scale · shape(w)) + t."""
    import trimesh
    from scipy.spatial.transform import Rotation
    from mitsuface.evaluate import SurfaceIndex
    Y = Y[np.all(np.isfinite(Y), 1)]
    Y = Y[np.random.default_rng(0).choice(len(Y), min(len(Y), points), replace=False)]
    B = t.identity_basis.astype(np.float64) * scale
    sel = np.sort(np.argsort(-np.sqrt((B ** 2).sum(2).mean(1)))[:modes])
    F = t.mesh.faces
    w, R, tt, log = w0.astype(np.float64).copy(), np.eye(3), np.zeros(3), []
    for _ in range(iters):
        Vm = (scale * t.shape(identity=w.astype(np.float32))) @ R.T + tt
        index = SurfaceIndex(Vm, F)
        cp, dist, tri = index.closest(Y)
        keep = dist <= np.quantile(dist, 1.0 - trim)
        yk, tri, cpk = Y[keep], tri[keep], cp[keep]
        n = index.face_normals[tri]
        bary = trimesh.triangles.points_to_barycentric(Vm[F[tri]], cpk)
        Bp = np.einsum("ij,pjn->pin", R, np.einsum("pk,npkj->pjn", bary, B[sel][:, F[tri]]))
        r = np.einsum("pj,pj->p", n, cpk - yk)
        m = yk.mean(0)
        J = np.hstack([np.cross(cpk - m, n), n, np.einsum("pj,pjn->pn", n, Bp)])
        A, g = J.T @ J / sigma_m ** 2, J.T @ r / sigma_m ** 2
        A[6:, 6:] += np.eye(len(sel)) / sigma_w ** 2
        if prior == "total":
            g[6:] += (w[sel] - w0[sel]) / sigma_w ** 2
        dx = -np.linalg.solve(A, g)
        Rd = Rotation.from_rotvec(dx[:3]).as_matrix()
        R, tt = Rd @ R, Rd @ (tt - m) + m + dx[3:6]
        w[sel] += dx[6:]
        log.append({"median_residual_mm": round(float(np.median(np.abs(r))) * 1e3, 4),
                    "rotation_deg": round(float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))), 4),
                    "weight_change": round(float(np.linalg.norm(w - w0)), 4)})
    return w, R, tt, log


def write_run(src: Path, dst: Path, identity: dict, cams: dict) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("overlay", "segmentation", "capture"))
    (dst / "identity.json").write_text(json.dumps(identity))
    for v, c in cams.items():
        (dst / "poses" / f"{v}.json").write_text(c.to_json())


def cameras(run: Path, truth: Path) -> dict:
    """Camera errors of an alignment run relative to its fitted head (``mitsuface evaluate --run``)."""
    from mitsuface.evaluate import evaluate_run
    a = evaluate_run(run, truth)
    keys = ("rotation_error_deg_head_aligned", "position_error_mm_head_aligned",
            "position_error_mm_scan_aligned")
    return {"views": {v: {k: a["views"][v][k] for k in keys} for v in VIEWS if v in a["views"]},
            "common_rotation_deg": {k: (x or {}).get("common_deg") for k, x in a.get("common_rotation", {}).items()}}


def structure_error(Y, align: Path, truth: Path) -> dict:
    from mitsuface.camera import Camera
    from mitsuface.evaluate import SurfaceIndex, icp, load_mesh_file
    Y = Y[np.all(np.isfinite(Y), 1)]
    tm = load_mesh_file(truth / "mesh.ply")
    est = Camera.from_json((align / "poses" / "front.json").read_text())
    tr = Camera.from_json(json.loads((truth / "views.json").read_text())["front"]["camera"])
    X = ((Y @ est.R.T + est.t) - tr.t) @ tr.R
    idx = SurfaceIndex(tm.vertices, tm.faces)
    d = idx.closest(X)[1]
    R, t = icp(tm.vertices, tm.faces, X[np.random.default_rng(0).choice(len(X), min(len(X), 20000), replace=False)])
    d2 = idx.closest((X - t) @ R)[1]
    return {"points": int(len(X)), "median_mm_front_camera": round(float(np.median(d)) * 1e3, 3),
            "median_mm_after_icp": round(float(np.median(d2)) * 1e3, 3),
            "p90_mm_after_icp": round(float(np.quantile(d2, 0.9)) * 1e3, 3)}


def self_check() -> dict:
    """The fit on exact points of a known head: 10 of the 40 targets changed (σ 0.1), the head
    turned by ~1° and moved by ~4 mm, 60 000 surface samples of its front half. Returns the
    fit's residual and its rotation, translation and weight errors."""
    import trimesh
    from scipy.spatial.transform import Rotation
    from mitsuface.template import load_template
    t = load_template("makehuman")
    B = t.identity_basis.astype(np.float64)
    sel = np.sort(np.argsort(-np.sqrt((B ** 2).sum(2).mean(1)))[:40])
    rng = np.random.default_rng(1)
    w0, wt = np.zeros(len(t.identity_names)), np.zeros(len(t.identity_names))
    wt[sel[:10]] = rng.normal(0, 0.1, 10)
    R0 = Rotation.from_rotvec(np.radians([0.8, -0.5, 0.3])).as_matrix()
    t0 = np.array([0.002, -0.001, 0.003])
    V = t.shape(identity=wt.astype(np.float32)).astype(np.float64)
    P, _ = trimesh.sample.sample_surface(trimesh.Trimesh(V, t.mesh.faces, process=False), 60000, seed=0)
    P = P[P[:, 2] > np.quantile(V[:, 2], 0.5)]
    w, R, tt, log = fit(t, w0, 1.0, P @ R0.T + t0, 40, 0.02, "total")
    return {"median_residual_mm": log[-1]["median_residual_mm"],
            "rotation_error_deg": round(float(np.degrees(np.linalg.norm(Rotation.from_matrix(R @ R0.T).as_rotvec()))), 4),
            "translation_error_mm": round(float(np.linalg.norm(tt - t0)) * 1e3, 3),
            "weight_error": round(float(np.linalg.norm(w - wt)), 4), "weight_change_true": round(float(np.linalg.norm(wt)), 4)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    if "--self-check" in sys.argv[1:]:
        import mitsuface  # noqa: F401
        print(json.dumps(self_check()))
        return
    ap.add_argument("--self-check", action="store_true",
                    help="only the fit on exact points of a known head (self_check); prints JSON")
    ap.add_argument("--seeds", required=True, help="e.g. 100-109 or 95,100")
    ap.add_argument("--align", required=True, help="alignment run path pattern with {seed}")
    ap.add_argument("--capture", required=True, help="synthetic capture path pattern with {seed} (capture/ and truth/)")
    ap.add_argument("--work", required=True, help="folder for the structures and the written runs")
    ap.add_argument("--modes", type=int, default=40)
    ap.add_argument("--sigma-w", type=float, default=0.01)
    ap.add_argument("--prior", choices=("step", "total"), default="step")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    import mitsuface  # noqa: F401  (one BLAS thread)
    from mitsuface.camera import Camera
    from mitsuface.cli import _parse_seeds
    from mitsuface.evaluate import align_rigid_landmarks, evaluate_geometry, face_crop, load_mesh_file
    from mitsuface.project_photons import fitted_head
    from mitsuface.template import load_template
    t = load_template("makehuman")
    res = {"settings": {"modes": a.modes, "sigma_w": a.sigma_w, "prior": a.prior}, "seeds": {}}
    for seed in _parse_seeds(a.seeds):
        align, cap = Path(a.align.format(seed=seed)), Path(a.capture.format(seed=seed))
        truth, work = cap / "truth", Path(a.work) / f"seed{seed:04d}"
        if not (align / "bundle.json").is_file() or not (truth / "mesh.ply").is_file():
            raise SystemExit(f"structure_head_fit.py: '{align}' has no bundle.json or '{truth}' no mesh.ply")
        Y = structure(align, cap / "capture", work / "structure.npz", t)
        ident = json.loads((align / "identity.json").read_text())
        scale = float(ident.get("scale") or 1.0)
        w0 = np.asarray(ident["identity"], np.float64)
        w, R, tt, log = fit(t, w0, scale, Y, a.modes, a.sigma_w, a.prior)
        cams = {pf.stem: Camera.from_json(pf.read_text()) for pf in (align / "poses").glob("*.json")
                if not pf.name.endswith(".info.json")}
        fitted = {v: Camera(c.K, c.width, c.height, c.R @ R, c.R @ tt + c.t) for v, c in cams.items()}
        tag = f"n{a.modes}_s{a.sigma_w}_{a.prior}"
        write_run(align, work / f"fitted_{tag}", dict(ident, identity=[float(x) for x in w]), fitted)
        Vo = np.asarray(fitted_head(align, t).vertices, np.float64)
        Vn = np.asarray(fitted_head(work / f"fitted_{tag}", t).vertices, np.float64)
        crop = face_crop(Vo, Vo[np.argmax(Vo[:, 2])], 0.095)
        Ru, tu = align_rigid_landmarks(Vo[crop], Vn[crop])
        carried = {v: Camera(c.K, c.width, c.height, c.R @ Ru, c.R @ tu + c.t) for v, c in fitted.items()}
        write_run(align, work / f"carried_{tag}", ident, carried)
        tm = load_mesh_file(truth / "mesh.ply")
        rec = {"fit": log[-1], "structure": structure_error(Y, align, truth),
               "head_face_crop_median_mm": {
                   k: round(float(evaluate_geometry(fitted_head(r, t), tm)["median_mm"]), 4)
                   for k, r in (("aligned", align), ("fitted", work / f"fitted_{tag}"))},
               "cameras": {k: cameras(r, truth) for k, r in (("aligned", align), ("fitted", work / f"fitted_{tag}"),
                                                            ("carried", work / f"carried_{tag}"))}}
        res["seeds"][str(seed)] = rec
        print(seed, json.dumps({k: rec[k] for k in ("fit", "head_face_crop_median_mm")}), flush=True)
    med = {}
    for k in ("aligned", "fitted", "carried"):
        for v in VIEWS:
            xs = [r["cameras"][k]["views"][v] for r in res["seeds"].values() if v in r["cameras"][k]["views"]]
            if xs:
                med.setdefault(k, {})[v] = {m: round(float(np.median([x[m] for x in xs])), 3) for m in xs[0]}
    res["median"] = med
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(med, indent=1))


if __name__ == "__main__":
    main()
