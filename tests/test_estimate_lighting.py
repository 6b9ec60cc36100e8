"""SH lighting estimation (§4.1, L_light): SH rotation, and recovery on a synthetic subject.

Truth: a synthetic subject (truth mesh and albedo) under world-fixed SH lighting while the head
turns; views rendered in memory (no JPEG / phone pipeline). Fit on front, left45, right45;
re-render the held-out left90 view with the estimate and compare to the truth-lighting render
(same seed, 512 spp, so Monte Carlo noise mostly cancels and the PSNR measures the lighting).
"""
import numpy as np
import pytest

from mitsuface import sh
from mitsuface.estimate_lighting import (ambient_sh, estimate_sh, estimate_sh_ad, estimate_sh_linear,
                                         head_rotation, masked_psnr)
from mitsuface.types import LightingSH

SEED, SIZE = 1, 96
FIT, HELD_OUT = ("front", "left45", "right45"), "left90"


def _rot_y(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_sh_rotation_round_trip_and_block_diagonal():
    for a in (17.0, 45.0, -90.0, 133.0):
        R, Rinv = sh.sh_rotation(_rot_y(a)), sh.sh_rotation(_rot_y(-a))
        assert np.abs(R @ Rinv - np.eye(9)).max() < 1e-9
        assert np.abs(R @ R.T - np.eye(9)).max() < 1e-9          # orthonormal basis → orthogonal
        mask = np.zeros((9, 9), bool)
        for lo, hi in ((0, 1), (1, 4), (4, 9)):
            mask[lo:hi, lo:hi] = True
        assert np.all(R[~mask] == 0)


def test_sh_rotation_equals_projection_of_rotated_function():
    """c' = R c reproduces f(G ω) on random directions, for a general (not only Y) rotation."""
    rng = np.random.default_rng(0)
    c = rng.standard_normal((9, 3))
    q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    G = q * np.sign(np.linalg.det(q))
    d = rng.standard_normal((500, 3))
    R = sh.sh_rotation(G)
    assert np.abs(sh.sh_basis(d) @ (R @ c) - sh.sh_basis(d @ G.T) @ c).max() < 1e-9


def test_head_rotation_matches_synth_environment_rotation():
    """head_rotation(yaw) @ world SH ≈ SH of synth.rotate_environment_yaw (its resampling error)."""
    from mitsuface.synth import rotate_environment_yaw, world_environment
    env = world_environment("sh", 3)
    cw = sh.envmap_to_sh(env)
    for yaw in (45.0, -30.0, 90.0):
        ref = sh.envmap_to_sh(rotate_environment_yaw(env, yaw))
        assert np.abs(head_rotation(yaw) @ cw - ref).max() < 2e-3 * np.abs(cw).max()


def test_validates_views():
    from mitsuface.camera import Camera
    from meshes_for_tests import uv_sphere
    cam = Camera.orbit(0, 0, 0.6, fov_deg=25, width=16, height=16)
    alb = np.full((4, 4, 3), 0.5, np.float32)
    with pytest.raises(ValueError, match="at least one"):
        estimate_sh_linear([], uv_sphere(), alb)
    with pytest.raises(ValueError, match=r"expected a \(16, 16, 3\) linear photo"):
        estimate_sh_linear([(np.zeros((8, 8, 3)), np.ones((16, 16), bool), cam, 0.0)], uv_sphere(), alb)
    with pytest.raises(ValueError, match="no foreground"):
        estimate_sh_ad([(np.zeros((16, 16, 3)), np.zeros((16, 16), bool), cam, 0.0)], uv_sphere(), alb)
    with pytest.raises(TypeError, match="expected a Camera"):
        estimate_sh_ad([(np.zeros((16, 16, 3)), np.ones((16, 16), bool), "cam", 0.0)], uv_sphere(), alb)


@pytest.fixture(scope="module")
def capture():
    from mitsuface import synth
    from mitsuface.render import raycast, render
    from mitsuface.template import load_template
    subject = synth.make_subject(load_template("makehuman"), SEED, albedo_size=256)
    env = synth.world_environment("sh", SEED)
    views = {}
    for v in FIT + (HELD_OUT,):
        yaw, cam = synth.view_camera(v, SEED, SIZE)
        img = render(subject.mesh, subject.albedo, cam, synth.head_lighting("sh", env, yaw), spp=64, seed=3)
        views[v] = (img, raycast(subject.mesh, cam)["mask"], cam, yaw)
    _, mask, cam, yaw = views[HELD_OUT]
    truth = render(subject.mesh, subject.albedo, cam, synth.head_lighting("sh", env, yaw), spp=512, seed=11)

    def held_out_psnr(world: LightingSH) -> float:
        head = LightingSH((head_rotation(yaw) @ world.coeffs).astype(np.float32))
        return masked_psnr(render(subject.mesh, subject.albedo, cam, head, spp=512, seed=11), truth, mask)

    return subject, [views[v] for v in FIT], held_out_psnr


def test_estimate_sh_recovers_held_out_view(capture):
    subject, fit, held_out_psnr = capture
    est = estimate_sh(fit, subject.mesh, subject.albedo)
    assert est.coeffs.shape == (9, 3) and est.coeffs.dtype == np.float32
    p = held_out_psnr(est)
    # start: the best ambient grey (brightness matched to the photos) is far off
    a = float(subject.albedo.mean())
    grey = ambient_sh(np.mean([img[m].mean() for img, m, _, _ in fit]) / a)
    p0 = held_out_psnr(grey)
    assert p >= 35.0, p
    assert p0 < 25.0 and p > p0 + 15.0, (p0, p)


def test_ad_from_grey_agrees_with_linear_solve(capture):
    subject, fit, held_out_psnr = capture
    lin = estimate_sh_linear(fit, subject.mesh, subject.albedo, spp=32)
    stats = {}
    ad = estimate_sh_ad(fit, subject.mesh, subject.albedo, iters=40, lr=0.05, spp=4, stats=stats)
    p_lin, p_ad = held_out_psnr(lin), held_out_psnr(ad)
    assert p_lin >= 35.0 and p_ad >= 33.0, (p_lin, p_ad)
    assert stats["loss"][-1] < 0.7 * stats["loss"][0]
