"""Regenerate mitsuface/data/mediapipe_mirror.npy: the left/right mirror permutation of the 478
MediaPipe face landmarks (``mirror[i]`` = the landmark at the mirror position of ``i``).

    .venv/bin/python tools/make_landmark_mirror.py FRONT_PHOTO [FRONT_PHOTO ...]

From frontal photos: the landmarks are reflected about the face's midline (least-squares line
through the midline points 10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 1, 19, 94, 2, 164, 0, 11, 12,
13, 14, 15, 16, 17, 18, 200, 199, 175, 152), the distances to the detected landmarks summed
over the photos, and the permutation is the optimal assignment (scipy linear_sum_assignment)
made symmetric (pairs that are not mutual are left to map to themselves).
"""
import sys
from pathlib import Path

import numpy as np

MIDLINE = (10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 1, 19, 94, 2, 164, 0, 11, 12, 13, 14, 15, 16,
           17, 18, 200, 199, 175, 152)


def main(paths):
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mitsuface.detect_landmarks import detect_landmarks, load_rgb8
    C = np.zeros((478, 478))
    n = 0
    for p in paths:
        lm = detect_landmarks(load_rgb8(p))
        if lm is None:
            continue
        xy = lm.xy[:478].astype(np.float64)
        m = xy[list(MIDLINE)]
        c = m.mean(0)
        _, _, vt = np.linalg.svd(m - c)
        d = vt[0] / np.linalg.norm(vt[0])                  # midline direction
        q = xy - c
        refl = c + 2 * np.outer(q @ d, d) - q             # reflection about the midline
        scale = np.ptp(xy[:, 1])
        C += cdist(refl, xy) / scale
        n += 1
    if n == 0:
        raise SystemExit("no landmarks found in any photo")
    _, col = linear_sum_assignment(C)
    mirror = np.arange(478)
    for i, j in enumerate(col):
        if col[j] == i:
            mirror[i] = j
    print(f"{n} photos; {int((mirror != np.arange(478)).sum())} landmarks paired, "
          f"{int((mirror == np.arange(478)).sum())} on the midline / unpaired")
    out = Path(__file__).resolve().parents[1] / "mitsuface" / "data" / "mediapipe_mirror.npy"
    np.save(out, mirror.astype(np.int16))
    print(out)


if __name__ == "__main__":
    main(sys.argv[1:])
