"""docs/align_head_fit.png: face-crop error maps (turbo, 0-2 mm, on the truth surface) of the
identity-fitted head and of head.ply for seeds 102 and 106, from the runs that
benchmarks/align_head_fit.py leaves in runs/bench/align_head_fit (session 26)."""
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from mitsuface.evaluate import geometry_errors, load_mesh_file, error_heatmap
rows = []
for s in (102, 106):
    d = Path(REPO / f'runs/bench/align_head_fit/seed{s:04d}'); tr = Path(REPO / f'runs/bench/refine_captures/seed{s:04d}_1024/truth')
    tm = load_mesh_file(tr / 'mesh.ply'); row = []
    for name, f in (('identity-fitted head', 'identity_head.ply'), ('head.ply (moved onto the structure)', 'head.ply')):
        ge = geometry_errors(load_mesh_file(d / f), tm)
        e = ge.errors_m * 1e3
        p = error_heatmap(tm, e, f'/tmp/hf_{s}_{f}.png', views=('front', 'side'), vmax_mm=2.0, size=320)
        im = cv2.copyMakeBorder(cv2.imread(str(p)), 30, 0, 0, 0, cv2.BORDER_CONSTANT, value=(255, 255, 255)); cv2.putText(im, f'seed {s}: {name}, crop median {np.nanmedian(e[ge.crop]):.3f} mm', (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        row.append(im)
    h = max(x.shape[0] for x in row); row = [cv2.copyMakeBorder(x, 0, h - x.shape[0], 0, 0, cv2.BORDER_CONSTANT, value=(255, 255, 255)) for x in row]
    rows.append(np.hstack(row))
w = max(x.shape[1] for x in rows); rows = [cv2.copyMakeBorder(x, 0, 0, 0, w - x.shape[1], cv2.BORDER_CONSTANT, value=(255, 255, 255)) for x in rows]
cv2.imwrite(str(REPO / 'docs' / 'align_head_fit.png'), np.vstack(rows))
