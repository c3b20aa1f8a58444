"""paiworld.geometry: rays, pose features, intrinsics scaling, frequency ladders."""
import math

import pytest
import torch

from paiworld import camera_rays, geo_rope_frequencies, pose_features, scale_intrinsics
from tests.utils import assert_close


def _rot(yaw, pitch, roll, dtype=torch.float64):
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    Rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=dtype)
    Ry = torch.tensor([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=dtype)
    Rx = torch.tensor([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=dtype)
    return Rz @ Ry @ Rx


def _intrinsics(fx, fy, cx, cy, dtype=torch.float64):
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=dtype)


def _random_rotation(*batch, dtype=torch.float64):
    q, r = torch.linalg.qr(torch.randn(*batch, 3, 3, dtype=dtype))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    return q * torch.det(q).sign().unsqueeze(-1).unsqueeze(-1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rays_are_unit_and_batched(dtype):
    K = _intrinsics(20.0, 22.0, 8.0, 6.0, dtype).expand(2, 3, 3, 3)
    R = _random_rotation(2, 3, dtype=dtype)
    rays = camera_rays(K, R, (5, 7))
    assert rays.shape == (2, 3, 35, 3) and rays.dtype == dtype
    assert_close("|ray|", rays.norm(dim=-1), torch.ones(2, 3, 35, dtype=dtype), atol=1e-6)


def test_principal_point_ray_is_optical_axis():
    h, w = 5, 7
    K = _intrinsics(30.0, 25.0, w / 2, h / 2)  # the centre of token (2, 3) is the principal point
    R = _random_rotation(4)
    rays = camera_rays(K, R, (h, w)).reshape(4, h, w, 3)
    assert_close("principal ray", rays[:, 2, 3], R[:, 2, :], atol=1e-12)


def test_ray_direction_follows_pixel_convention():
    """Column index moves along +x of the camera, row index along +y (OpenCV)."""
    rays = camera_rays(_intrinsics(10.0, 10.0, 2.0, 2.0), torch.eye(3, dtype=torch.float64), (4, 4))
    grid = rays.reshape(4, 4, 3)
    assert grid[0, 3, 0] > grid[0, 0, 0] and grid[3, 0, 1] > grid[0, 0, 1]
    expected = torch.nn.functional.normalize(torch.tensor([(3.5 - 2) / 10, (0.5 - 2) / 10, 1.0],
                                                          dtype=torch.float64), dim=0)
    assert_close("ray of token (0, 3)", grid[0, 3], expected, atol=1e-12)


def test_pose_features_of_known_rotation():
    yaw, pitch, roll = 0.3, -0.4, 1.1
    R = _rot(yaw, pitch, roll)
    t = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    f = pose_features(R, t)
    assert f.shape == (12,)
    assert_close("angles", f[:3], torch.tensor([yaw, pitch, roll], dtype=torch.float64), atol=1e-12)
    assert_close("t", f[3:6], t, atol=0)
    centre = f[6:9]
    assert_close("R centre + t", R @ centre + t, torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert_close("axis", f[9:12], R.T @ torch.tensor([0.0, 0, 1], dtype=torch.float64), atol=1e-12)


def test_pose_features_identity_and_broadcast():
    R = torch.eye(3, dtype=torch.float32).expand(2, 4, 3, 3)
    t = torch.tensor([1.0, 2.0, 3.0])
    f = pose_features(R, t)
    assert f.shape == (2, 4, 12)
    expected = torch.tensor([0, 0, 0, 1, 2, 3, -1, -2, -3, 0, 0, 1], dtype=torch.float32)
    assert_close("identity pose", f, expected.expand(2, 4, 12), atol=0)


def test_pose_pitch_is_clamped_at_gimbal_lock():
    R = _rot(0.2, math.pi / 2, 0.0)
    R[2, 0] = -1.0 - 1e-9  # rounding past the domain of asin
    f = pose_features(R, torch.zeros(3, dtype=torch.float64))
    assert torch.isfinite(f).all() and abs(f[1].item() - math.pi / 2) < 1e-12


def test_scale_intrinsics_round_trip_and_ray_consistency():
    K = _intrinsics(500.0, 480.0, 320.0, 240.0)
    Kt = scale_intrinsics(K, (480, 640), (30, 40))
    assert_close("round trip", scale_intrinsics(Kt, (30, 40), (480, 640)), K, atol=1e-9)
    R = _random_rotation()
    token_rays = camera_rays(Kt, R, (30, 40)).reshape(30, 40, 3)
    # token (row 7, col 11) covers image pixels [176, 192) x [112, 128): its centre is (184, 120)
    pix = torch.tensor([184.0, 120.0, 1.0], dtype=torch.float64)
    expected = torch.nn.functional.normalize(R.T @ torch.linalg.solve(K, pix), dim=0)
    assert_close("token ray vs image ray", token_rays[7, 11], expected, atol=1e-12)


def test_geometry_gradcheck():
    K = _intrinsics(20.0, 22.0, 3.0, 2.0).requires_grad_()
    R = _random_rotation().requires_grad_()
    t = torch.randn(3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda K, R: camera_rays(K, R, (2, 3)), (K, R))
    assert torch.autograd.gradcheck(pose_features, (R, t))
    assert torch.autograd.gradcheck(lambda K: scale_intrinsics(K, (8, 8), (2, 4)), (K,))


@pytest.mark.parametrize("head_dim", [4, 32, 80, 128, 256])
def test_frequency_ladders(head_dim):
    rf, pf = geo_rope_frequencies(head_dim)
    n = head_dim // 4
    assert rf.shape == pf.shape == (n,) and rf.dtype == torch.float32
    assert rf[0] == 64.0 and pf[0] == 8.0
    assert (rf[1:] <= rf[:-1]).all() and (pf[1:] <= pf[:-1]).all()
    if n > 3:  # one level per 3 ray components, geometric down to the minimum
        assert (rf[::3][:-1] > rf[::3][1:]).all()
        assert rf[0] == rf[1] == rf[2] and rf[-1] == pytest.approx(1.0)


@pytest.mark.parametrize("bad, exc", [(30, ValueError), (260, ValueError), (0, ValueError),
                                      (64.0, TypeError)])
def test_frequency_ladders_reject_bad_head_dim(bad, exc):
    with pytest.raises(exc, match="head_dim"):
        geo_rope_frequencies(bad)


def test_geometry_rejects_bad_input():
    with pytest.raises(ValueError, match="K must have shape"):
        camera_rays(torch.eye(4), torch.eye(3), (2, 2))
    with pytest.raises(TypeError, match="K must be float32 or float64"):
        camera_rays(torch.eye(3, dtype=torch.float16), torch.eye(3), (2, 2))
    with pytest.raises(TypeError, match="grid_hw"):
        camera_rays(torch.eye(3), torch.eye(3), (2.0, 2))
    with pytest.raises(ValueError, match="t must have shape"):
        pose_features(torch.eye(3), torch.zeros(4))
    with pytest.raises(ValueError, match="to_hw must be positive"):
        scale_intrinsics(torch.eye(3), (4, 4), (0, 2))
