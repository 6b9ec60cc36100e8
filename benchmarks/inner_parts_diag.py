"""How much of a refined run's all-vertex error is its inner parts (teeth, tongue, mouth bag,
eyeballs), and what placing them otherwise would give.

    .venv/bin/python benchmarks/inner_parts_diag.py --seeds 121-124 \\
        --runs 'runs/bench/refine/s32f/full/seed{seed:04d}' \\
        --out benchmarks/results/inner_parts_s33.json

For every finished ``mitsuface refine`` run (a run of ``benchmarks/refine.py``, with
``landmark_fitted_start.ply`` beside its stages) the last refined mesh is measured as
``mitsuface evaluate`` does (landmarks, ICP, face crop; all-vertex and visible-surface
protocols) against ``runs/bench/refine_captures/seedNNNN_<size>/truth``, with the crop's median
split into the inner parts (``structure_fit.inner_vertices``: the ``mouth_interior``,
``eye_left`` and ``eye_right`` faces' vertices) and the rest. Then the same mesh with only the
inner parts' vertices replaced (the skin is the run's own in every variant):

- ``oracle``: the truth's own inner vertices, mapped into the run's frame by the inverse of the
  evaluation's rigid map of the refined mesh (a bound: what perfect inner parts would give);
- ``w_true_similarity``: the template at the subject's *true* identity weights (the synthetic
  truth's inner parts are exactly that: ``synth.smooth_displacement`` is zero on them), placed by
  the least-squares similarity of its skin onto the refined skin (what a perfect identity fit
  would give, with the frame taken from the refined surface);
- ``identity_refit``: the same with identity weights refitted to the refined skin (alternating
  similarity / ridge least squares, λ = 1e-5; no truth used);
- ``start_similarity``: the landmark-fitted start's inner parts moved by the similarity of its
  skin onto the refined skin (no truth used).

Skin here: the vertices of the skin, nose, lip and brow faces outside the inner parts. Nothing is
re-run; one evaluation is ~8 s per protocol.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SKIN_REGIONS = ("skin", "nose", "upper_lip", "lower_lip", "brow_left", "brow_right")


def umeyama(X, Y):
    """(s, R, t) with s R X + t ≈ Y in least squares; X, Y (N, 3)."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float((S * np.diag(D)).sum() / (Xc ** 2).sum(1).mean())
    return s, R, my - s * R @ mx


def placed(X, mask, V):
    """X (V, 3) moved by the similarity of X[mask] onto V[mask]."""
    s, R, t = umeyama(X[mask], V[mask])
    return s * X @ R.T + t


def identity_refit(T0, B, V, mask, lam=1e-5, iters=8):
    """Identity weights w (K,) and the template shape T0 + B·w placed onto V by similarity,
    fitted to V[mask] by alternating similarity and ridge least squares. B (K, V, 3)."""
    A = B[:, mask].reshape(len(B), -1).T
    w = np.zeros(len(B))
    for _ in range(iters):
        X = T0 + np.tensordot(w, B, 1)
        s, R, t = umeyama(X[mask], V[mask])
        Y = ((V - t) @ R) / s - T0
        w = np.linalg.solve(A.T @ A + lam * np.eye(len(B)), A.T @ Y[mask].ravel())
    return w, placed(T0 + np.tensordot(w, B, 1), mask, V)


def measure(t, V, truth_dir, inner):
    """Face-crop medians (mm) of the mesh with vertices V (template topology) against the truth,
    all-vertex (also split into inner / other) and visible; and the evaluation's rigid map."""
    from mitsuface.evaluate import (REGION_NAMES, _load_landmarks, _same_topology_landmarks,
                                    evaluation_regions, geometry_errors, load_mesh_file,
                                    truth_visible)
    truth = load_mesh_file(truth_dir / "mesh.ply")
    pred = t.mesh.with_vertices(np.asarray(V, np.float32))
    tl = _load_landmarks(truth_dir / "landmarks_3d.json")
    pl = _same_topology_landmarks(pred, truth, truth_dir / "landmarks.json")
    nose = truth.vertices[np.argmax(truth.vertices[:, 2])]
    regions = evaluation_regions(np.load(truth_dir / "vertex_regions.npy"), REGION_NAMES,
                                 truth.vertices, nose)
    ge = geometry_errors(pred, truth, tl, pl, regions)
    gv = geometry_errors(pred, truth, tl, pl, regions, visible=truth_visible(truth_dir, truth))
    e, ev = ge.errors_m * 1e3, gv.errors_m * 1e3
    med = lambda x: round(float(np.median(x)), 4)  # noqa: E731
    return {"all": med(e[ge.crop]), "all_inner": med(e[ge.crop & inner]),
            "all_other": med(e[ge.crop & ~inner]), "visible": med(ev[gv.crop]),
            "regions": {k: round(float(np.nanmedian(e[m])), 4) for k, m in ge.regions.items()
                        if m.any()}}, ge


def diagnose(run: Path, truth_dir: Path) -> dict:
    from mitsuface.evaluate import load_mesh_file
    from mitsuface.structure_fit import inner_vertices
    from mitsuface.template import load_template
    from benchmarks.refine_visible import last_mesh

    t = load_template("makehuman")
    T0 = t.mesh.vertices.astype(np.float64)
    B = t.identity_basis.astype(np.float64)
    inner = inner_vertices(t)
    vlab = np.full(len(T0), -1)
    vlab[t.mesh.faces.ravel()] = np.repeat(np.asarray(t.region), 3)
    skin = np.isin(vlab, [t.region_names.index(r) for r in SKIN_REGIONS]) & ~inner

    mesh_file = last_mesh(run)
    V = load_mesh_file(mesh_file).vertices.astype(np.float64)
    start = load_mesh_file(run / "landmark_fitted_start.ply").vertices.astype(np.float64)
    truth = load_mesh_file(truth_dir / "mesh.ply")
    w_true = np.asarray(json.loads((truth_dir / "weights.json").read_text())["identity"], np.float64)

    out = {"run": str(run), "mesh": str(mesh_file), "truth": str(truth_dir)}
    out["start"], _ = measure(t, start, truth_dir, inner)
    out["refined"], ge = measure(t, V, truth_dir, inner)
    out["inner_fraction_of_crop"] = round(float(inner[ge.crop].mean()), 4)

    variants = {}
    Vo = V.copy()
    Vo[inner] = ((truth.vertices[inner] - ge.t) @ ge.R) / ge.s
    variants["oracle"] = Vo
    Vw = V.copy()
    Vw[inner] = placed(T0 + np.tensordot(w_true, B, 1), skin, V)[inner]
    variants["w_true_similarity"] = Vw
    w, X = identity_refit(T0, B, V, skin)
    Vr = V.copy()
    Vr[inner] = X[inner]
    variants["identity_refit"] = Vr
    Vs = V.copy()
    Vs[inner] = placed(start, skin, V)[inner]
    variants["start_similarity"] = Vs
    for name, Vx in variants.items():
        out[name], _ = measure(t, Vx, truth_dir, inner)
    out["identity_refit"]["w_rms_error"] = round(float(np.sqrt(((w - w_true) ** 2).mean())), 4)
    out["identity_refit"]["skin_rms_mm"] = round(float(np.sqrt(((X[skin] - V[skin]) ** 2)
                                                               .sum(1).mean())) * 1e3, 4)
    s0 = out["start"]["all"]
    out["all_change_pct"] = {k: round(100.0 * (out[k]["all"] / s0 - 1.0), 1)
                             for k in ("refined", *variants)}
    return out


def main(argv=None) -> int:
    from benchmarks.common import seeds_cli
    return seeds_cli(__doc__, "inner_parts_diag",
                     lambda seed, run, capture: diagnose(run, capture / "truth"),
                     show=lambda r: r["all_change_pct"], argv=argv)


if __name__ == "__main__":
    raise SystemExit(main())
