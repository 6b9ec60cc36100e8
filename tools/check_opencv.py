"""Check (and with ``--fix`` repair) that exactly one OpenCV is installed: the headless contrib build.

mediapipe's metadata requires ``opencv-contrib-python`` (the GUI build). Installed next to
``opencv-contrib-python-headless`` both write the same ``cv2/`` package, and uninstalling one
deletes files of the other. ``make setup`` therefore installs mediapipe with ``--no-deps``
(requirements-mediapipe.txt) and runs this script with ``--fix``: any other OpenCV distribution
is uninstalled and the headless contrib build reinstalled over the damaged ``cv2/``.

Exit code 0 when exactly ``opencv-contrib-python-headless`` is installed and ``import cv2``
works; 1 otherwise (with one line saying what was found).
"""
from __future__ import annotations

import argparse
import importlib.metadata as md
import subprocess
import sys

WANTED = "opencv-contrib-python-headless"


def opencv_distributions() -> dict:
    """``{normalised distribution name: version}`` of every installed distribution named opencv*."""
    out = {}
    for dist in md.distributions():
        name = (dist.metadata["Name"] or "").lower().replace("_", "-")
        if name.startswith("opencv"):
            out[name] = dist.version
    return out


def fix() -> None:
    found = opencv_distributions()
    others = sorted(n for n in found if n != WANTED)
    if not others:
        return
    pip = [sys.executable, "-m", "pip", "-q"]
    print(f"check_opencv: removing {', '.join(others)} (keeping {WANTED})")
    subprocess.run(pip + ["uninstall", "-y", *others], check=True)
    spec = f"{WANTED}=={found[WANTED]}" if WANTED in found else WANTED
    subprocess.run(pip + ["install", "--force-reinstall", "--no-deps", spec], check=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fix", action="store_true", help="uninstall other OpenCV distributions")
    args = ap.parse_args(argv)
    if args.fix:
        fix()
    found = opencv_distributions()
    if list(found) != [WANTED]:
        print(f"check_opencv: expected only {WANTED}, found "
              f"{', '.join(f'{k} {v}' for k, v in found.items()) or 'no OpenCV'}; "
              "run 'python tools/check_opencv.py --fix'", file=sys.stderr)
        return 1
    r = subprocess.run([sys.executable, "-c", "import cv2; print(cv2.__version__)"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        print(f"check_opencv: {WANTED} {found[WANTED]} is installed but 'import cv2' fails: "
              f"{r.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return 1
    print(f"check_opencv: only {WANTED} {found[WANTED]} (cv2 {r.stdout.strip()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
