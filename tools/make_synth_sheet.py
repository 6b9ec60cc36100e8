"""Contact sheet of synthetic captures for the README: five views × three seeds.

    .venv/bin/python tools/make_synth_sheet.py [--seeds 1,2,3] [--size 512] [--out docs/synth_contact_sheet.jpg]
"""
import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from mitsuface.synth import synthesize

ORDER = ("right90", "right45", "front", "left45", "left90")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--out", default="docs/synth_contact_sheet.jpg")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, s in enumerate(int(x) for x in a.seeds.split(",")):
            light = ("env", "sh", "studio")[k % 3]
            back = ("plain", "cluttered")[k % 2]
            out = synthesize(s, Path(tmp) / f"s{s}", size=a.size, spp=a.spp, lighting=light,
                             backdrop=back, progress=False)
            tiles = []
            for v in ORDER:
                im = cv2.resize(cv2.imread(str(out / "capture" / f"{v}.jpg")), (a.tile, a.tile),
                                interpolation=cv2.INTER_AREA)
                cv2.putText(im, f"seed {s} {v} ({light}, {back})" if v == "right90" else v,
                            (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
                tiles.append(im)
            rows.append(np.concatenate(tiles, axis=1))
    out = Path(a.out)
    if not out.suffix:                       # a folder: use the default file name inside it
        out = out / "synth_contact_sheet.jpg"
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.concatenate(rows, axis=0), [cv2.IMWRITE_JPEG_QUALITY, 88])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
