"""benchmarks/compare_runs.py: reruns that differ only in wall times compare as identical; a changed
number, pixel or file is found and located."""
import importlib.util
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def _module():
    spec = importlib.util.spec_from_file_location("compare_runs", REPO / "benchmarks" / "compare_runs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(root: Path, pose_t: float, seconds: float, pixel: int) -> Path:
    (root / "poses").mkdir(parents=True)
    (root / "poses" / "front.json").write_text(json.dumps({"R": [[1, 0, 0]], "t": [0.0, 0.0, pose_t]}))
    (root / "summary.json").write_text(json.dumps({"step_seconds": {"bundle": seconds}, "views": 5}))
    img = np.zeros((8, 8), np.uint8)
    img[3, 3] = pixel
    import cv2
    cv2.imwrite(str(root / "seg.png"), img)
    return root


def test_timings_are_ignored_and_a_changed_value_pixel_or_file_is_located(tmp_path):
    cr = _module()
    a = _run(tmp_path / "a", 0.5, 12.0, 0)
    assert cr.compare_runs(a, _run(tmp_path / "b", 0.5, 99.0, 0)) == {}
    c = _run(tmp_path / "c", 0.5004, 12.0, 7)
    (a / "extra.txt").write_text("x")
    res = cr.compare_runs(a, c)
    assert res["poses/front.json"]["values_differ"] == 1
    assert res["poses/front.json"]["at"] == ".t[2]"
    assert abs(res["poses/front.json"]["max_abs_diff"] - 0.0004) < 1e-9
    assert res["seg.png"] == {"pixels_differ": 1, "share": round(1 / 64, 5)}
    assert res["extra.txt"] == {"missing_in_b": True}
    assert "summary.json" not in res
