"""SH lighting estimation (§4.1, L_light): held-out-view PSNR over seeds, truth vs template geometry.

Per seed: a synthetic subject under world-fixed SH lighting (``synth.world_environment("sh")``),
views front/left45/right45 rendered in memory (path, ``--photo-spp``; no phone pipeline), poses
and albedo from the truth. The lighting is fitted with :func:`estimate_sh_linear` (exact least
squares over basis renders) followed by :func:`estimate_sh_ad` (Adam through prb), i.e.
:func:`estimate_sh`, once on the **truth mesh** and once on the **template mesh** (the neutral
MakeHuman template: same topology and UVs, wrong identity; fit mask = photo mask ∩ template
silhouette). The estimate is scored on the held-out left90 view re-rendered on the truth mesh,
against the truth-lighting render (same seed, ``--eval-spp``, peak = max truth over the mask).
Also reported: the best ambient-grey start, seconds per basis render set / per AD iteration
(first seed includes JIT compilation; medians over seeds). JSON: benchmarks/results/estimate_lighting.json.

    .venv/bin/python benchmarks/estimate_lighting.py [--seeds 10] [--size 96] [--iters 20]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, peak_rss_mib, write_json  # noqa: E402

from mitsuface import synth  # noqa: E402
from mitsuface.estimate_lighting import (ambient_sh, estimate_sh_ad, estimate_sh_linear,  # noqa: E402
                                         head_rotation, masked_psnr)
from mitsuface.render import raycast, render  # noqa: E402
from mitsuface.template import load_template  # noqa: E402
from mitsuface.types import LightingSH  # noqa: E402

FIT, HELD_OUT = ("front", "left45", "right45"), "left90"


def fit(views, mesh, albedo, a):
    t0 = time.perf_counter()
    lin = estimate_sh_linear(views, mesh, albedo, spp=a.basis_spp, seed=0)
    t_lin = time.perf_counter() - t0
    stats = {}
    est = estimate_sh_ad(views, mesh, albedo, init=lin, iters=a.iters, lr=a.lr, spp=a.spp, seed=7919,
                         stats=stats)
    return lin, est, t_lin, stats["seconds_per_iter"]


def one_seed(T, seed, a):
    s = synth.make_subject(T, seed, albedo_size=256)
    env = synth.world_environment("sh", seed)
    views = {}
    for v in FIT + (HELD_OUT,):
        yaw, cam = synth.view_camera(v, seed, a.size)
        img = render(s.mesh, s.albedo, cam, synth.head_lighting("sh", env, yaw), spp=a.photo_spp, seed=3)
        views[v] = (img, raycast(s.mesh, cam)["mask"], cam, yaw)
    _, hmask, hcam, hyaw = views[HELD_OUT]
    truth = render(s.mesh, s.albedo, hcam, synth.head_lighting("sh", env, hyaw), spp=a.eval_spp, seed=11)

    def score(world):
        head = LightingSH((head_rotation(hyaw) @ world.coeffs).astype(np.float32))
        return masked_psnr(render(s.mesh, s.albedo, hcam, head, spp=a.eval_spp, seed=11), truth, hmask)

    fit_views = [views[v] for v in FIT]
    grey = ambient_sh(np.mean([i[m].mean() for i, m, _, _ in fit_views]) / float(s.albedo.mean()))
    res = {"seed": seed, "psnr_grey_start_db": score(grey)}
    for name, mesh, vs in (("truth_geometry", s.mesh, fit_views),
                           ("template_geometry", T.mesh,
                            [(i, m & raycast(T.mesh, c)["mask"], c, y) for i, m, c, y in fit_views])):
        lin, est, t_lin, t_it = fit(vs, mesh, s.albedo, a)
        res[name] = {"psnr_linear_db": score(lin), "psnr_db": score(est), "seconds_linear": t_lin,
                     "seconds_per_ad_iter": t_it, "coeffs_world": np.round(est.coeffs, 5).tolist()}
    return res


def summary(rows, key):
    x = np.array([r[key[0]][key[1]] if len(key) == 2 else r[key[0]] for r in rows])
    return {"median": float(np.median(x)), "min": float(x.min()), "max": float(x.max()), "n": int(len(x))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--photo-spp", type=int, default=64)
    ap.add_argument("--eval-spp", type=int, default=512)
    ap.add_argument("--basis-spp", type=int, default=64)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "estimate_lighting.json"))
    a = ap.parse_args()
    T = load_template("makehuman")
    rows = []
    for seed in range(a.seeds):
        t0 = time.perf_counter()
        rows.append(one_seed(T, seed, a))
        r = rows[-1]
        print(f"seed {seed}: grey {r['psnr_grey_start_db']:.1f} dB, truth geometry "
              f"{r['truth_geometry']['psnr_db']:.1f} dB (linear {r['truth_geometry']['psnr_linear_db']:.1f}), "
              f"template geometry {r['template_geometry']['psnr_db']:.1f} dB "
              f"(linear {r['template_geometry']['psnr_linear_db']:.1f}); {time.perf_counter() - t0:.0f} s",
              flush=True)
        res = {"benchmark": "estimate_lighting", "machine": machine(), "args": vars(a),
               "views_fit": list(FIT), "view_held_out": HELD_OUT, "peak_rss_mib": peak_rss_mib(),
               "summary": {k: summary(rows, key) for k, key in (
                   ("psnr_grey_start_db", ("psnr_grey_start_db",)),
                   ("psnr_truth_geometry_db", ("truth_geometry", "psnr_db")),
                   ("psnr_truth_geometry_linear_db", ("truth_geometry", "psnr_linear_db")),
                   ("psnr_template_geometry_db", ("template_geometry", "psnr_db")),
                   ("psnr_template_geometry_linear_db", ("template_geometry", "psnr_linear_db")),
                   ("seconds_per_ad_iter", ("truth_geometry", "seconds_per_ad_iter")),
                   ("seconds_linear", ("truth_geometry", "seconds_linear")))},
               "seeds": rows}
        write_json(a.out, res)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
