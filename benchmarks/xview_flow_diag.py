"""Diagnosis: how well each optical-flow setting's L_xview parallax triangulates the true depth change.

    .venv/bin/python benchmarks/xview_flow_diag.py "[21,22]"

Seeds' start meshes (fitted heads) with truth cameras in their frame (runs of
benchmarks/truth_cameras.py, runs/bench/truthcam/seeds21-25), pairs front <-> left 45 degrees:
per flow (DIS medium, DIS fine = cross_view "fine", Farneback) the correlation and the median
absolute error of the triangulated depth change n.(X* - x0) against the true one (truth surface
along the start normal, rigidly aligned on the face crop).
"""
import sys
from pathlib import Path
import numpy as np, cv2
import mitsuface.cross_view as cv
from mitsuface.camera import Camera
from mitsuface.detect_landmarks import load_rgb8
from mitsuface.evaluate import CROP_RADIUS, align_rigid_landmarks, face_crop, load_mesh_file
from mitsuface.imageio import srgb_decode
from mitsuface.project_photons import fitted_head, project_photons
from mitsuface.render import raycast_pixels
from mitsuface.template import load_template
t = load_template("makehuman")
orig = cv.texture_flow
def make(kind):
    def flow(a, b):
        to8 = lambda x: np.clip(x * 40.0 + 128.0, 0, 255).astype(np.uint8)
        A, B = to8(a), to8(b)
        if kind.startswith("dis"):
            preset = {"dis_medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, "dis_fine": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
                      "dis_fast": cv2.DISOPTICAL_FLOW_PRESET_FAST}[kind]
            dis = cv2.DISOpticalFlow_create(preset)
            if kind == "dis_fine":
                dis.setFinestScale(0); dis.setPatchSize(8); dis.setPatchStride(2)
                dis.setGradientDescentIterations(50); dis.setVariationalRefinementIterations(10)
            f = lambda x, y: dis.calc(x, y, None)
        else:
            f = lambda x, y: cv2.calcOpticalFlowFarneback(x, y, None, 0.5, 4, 11, 5, 5, 1.1, 0)
        fw, bw = f(A, B), f(B, A)
        h, w = a.shape
        xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        back = cv2.remap(bw, xs + fw[..., 0], ys + fw[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(1e3, 1e3))
        return fw, np.linalg.norm(fw + back, axis=-1) <= cv.FB_MAX_PX
    return flow
for seed in eval(sys.argv[1]):
    run = Path(f"runs/bench/truthcam/seeds21-25/seed{seed:04d}")
    cap = Path(f"runs/bench/refine_captures/seed{seed:04d}_512")
    start = fitted_head(run, t)
    truth = load_mesh_file(cap / "truth" / "mesh.ply"); vt = truth.vertices.astype(np.float64)
    crop = face_crop(vt, vt[np.argmax(vt[:, 2])], CROP_RADIUS)
    R, tg = align_rigid_landmarks(start.vertices.astype(np.float64)[crop], vt[crop])
    truth = truth.with_vertices(((vt - tg) @ R).astype(np.float32))
    for src, dst in (("front", "left45"), ("left45", "front")):
        cams = {v: Camera.from_json((run / "poses" / f"{v}.json").read_text()) for v in (src, dst)}
        photo = {v: srgb_decode(load_rgb8(cap / "capture" / f"{v}.jpg").astype(np.float32) / 255).astype(np.float32) for v in cams}
        face = cv2.imread(str(run / "segmentation" / f"{dst}_photo.png"), cv2.IMREAD_UNCHANGED) > 0
        tex, _ = project_photons(photo[src], start, cams[src], 1024)
        for kind in ("dis_medium", "dis_fine", "farneback"):
            cv.texture_flow = make(kind)
            pr = cv.pair_terms(start, photo[src], cams[src], photo[dst], cams[dst], face, 1024, texture_j=tex)
            x0 = np.einsum("jc,jcd->jd", pr.samples.bary.astype(np.float64), start.vertices.astype(np.float64)[start.faces[pr.samples.face]])
            hit = raycast_pixels(truth, cams[src], cams[src].project(x0))
            true_dz = ((np.nan_to_num(hit["position"]) - x0) * pr.normals).sum(1)
            est_dz = ((pr.points - x0) * pr.normals).sum(1)
            ok = hit["mask"]
            print(seed, f"{src}->{dst}", kind, "n", int(ok.sum()), "corr %.3f" % np.corrcoef(est_dz[ok], true_dz[ok])[0, 1],
                  "median abs err %.3f mm" % (1e3 * np.median(np.abs(est_dz[ok] - true_dz[ok]))),
                  "true %.3f" % (1e3 * np.median(np.abs(true_dz[ok]))), flush=True)
