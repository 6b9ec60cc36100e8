"""§4.2 `mitsuface surrogate`: synthesize (256 px, 4 spp, front + left45) → align → surrogate.

Checks the files of every view, that warping raises the photo-vs-render segmentation IoU, that
the run resumes (done views skipped, outputs untouched) and the one-line error without a run.
"""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from mitsuface.imageio import load_image
from mitsuface.synth import synthesize


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "mitsuface", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("surrogate")
    subj, run = root / "subject", root / "run"
    synthesize(3, subj, size=256, spp=4, views=("front", "left45"), progress=False)
    res = _cli("align", subj, "--out", run)
    assert res.returncode == 0, res.stderr[-2000:]
    res = _cli("surrogate", subj, "--run", run, "--texture-size", 256)
    assert res.returncode == 0, res.stderr[-2000:]
    return subj, run, res


def test_surrogate_writes_every_view(run):
    subj, run, res = run
    for view in ("front", "left45"):
        d = run / "surrogate"
        tex = load_image(d / f"{view}.exr")
        cov = cv2.imread(str(d / f"{view}_coverage.png"), cv2.IMREAD_UNCHANGED)
        assert tex.shape == (256, 256, 3) and np.isfinite(tex).all()
        assert cov.shape == (256, 256) and (cov > 128).sum() > 1000     # the face got photo colour
        assert (d / f"{view}.png").is_file() and (d / f"{view}_warped.png").is_file()
        info = json.loads((d / f"{view}.json").read_text())
        for k in ("flow_s", "projection_s", "segmentation_s", "iou_before", "iou_after"):
            assert k in info
        assert info["mean_iou_after"] > info["mean_iou_before"] + 0.05, info
        assert info["iou_after"]["skin"] > 0.95, info["iou_after"]
        assert f"{view}: mean IoU" in res.stdout


def test_surrogate_resumes_and_reports_errors(run, tmp_path):
    subj, run, _ = run
    before = (run / "surrogate" / "front.exr").read_bytes()
    res = _cli("surrogate", subj, "--run", run, "--texture-size", 256)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (run / "surrogate" / "front.exr").read_bytes() == before
    res = _cli("surrogate", subj, "--run", tmp_path / "nothing")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mitsuface: error: ") and "align" in lines[0]
