"""paiworld.data: scene generator and ray caster, patch codec, offline teacher, consistency,
image metrics."""
from __future__ import annotations

import math

import pytest
import torch

from paiworld.data import (
    CLIP_KEYS,
    TRAJECTORY_POINTS,
    VIEW_NAMES,
    GeometryTeacher,
    PatchCodec,
    SceneConfig,
    SceneDataset,
    Teacher,
    backproject,
    caption_dim,
    cross_view_consistency,
    dct_matrix,
    generate_clips,
    pairwise_consistency,
    project,
    psnr,
    render,
    sample_scenes,
    ssim,
    warp_view,
)
from paiworld.data.scenes import BOX, CYLINDER, SPHERE

CONFIG = SceneConfig(image_size=32, frames=3)


@pytest.fixture(scope="module")
def clips():
    return generate_clips(3, CONFIG, torch.Generator().manual_seed(7))


def _rot_z(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                         [0.0, 0.0, 1.0]])


def test_clip_shapes_and_ranges(clips):
    B, V, T, (H, W) = 3, len(VIEW_NAMES), CONFIG.frames, CONFIG.image_size
    P = TRAJECTORY_POINTS
    expected = {"rgb": (B, V, 3, T, H, W), "depth": (B, V, T, H, W), "K": (B, T, V, 3, 3),
                "R": (B, T, V, 3, 3), "t": (B, T, V, 3), "points": (B, T, P, 3),
                "gripper": (B, T, P), "caption": (B, caption_dim(CONFIG))}
    assert set(clips) == set(CLIP_KEYS)
    for key, shape in expected.items():
        assert tuple(clips[key].shape) == shape, f"{key}: {tuple(clips[key].shape)} != {shape}"
        assert clips[key].dtype == torch.float32, f"{key}: {clips[key].dtype}"
        assert torch.isfinite(clips[key]).all(), f"{key} has non-finite values"
    assert 0 <= clips["rgb"].min() and clips["rgb"].max() <= 1
    assert (clips["depth"] >= 0).all()
    assert (clips["depth"] > 0).float().mean() > 0.9, "most rays should hit the table or objects"
    eye = torch.eye(3).expand(B, T, V, 3, 3)
    torch.testing.assert_close(clips["R"] @ clips["R"].transpose(-1, -2), eye, atol=1e-5, rtol=0)
    assert ((clips["gripper"] >= 0) & (clips["gripper"] <= 1)).all()


def test_fixed_cameras_stay_and_wrist_camera_moves(clips):
    R, t = clips["R"], clips["t"]
    for view in (0, 1):  # egocentric, eye-to-hand
        assert torch.equal(R[:, :1, view].expand_as(R[:, :, view]), R[:, :, view]), view
        assert torch.equal(t[:, :1, view].expand_as(t[:, :, view]), t[:, :, view]), view
    assert (t[:, 1:, 2] - t[:, :-1, 2]).abs().amax() > 1e-3, "the wrist camera should move"


def test_same_seed_same_clips_other_seed_differs():
    small = SceneConfig(image_size=16, frames=2)
    a = generate_clips(2, small, torch.Generator().manual_seed(3))
    b = generate_clips(2, small, torch.Generator().manual_seed(3))
    c = generate_clips(2, small, torch.Generator().manual_seed(4))
    for key in CLIP_KEYS:
        assert torch.equal(a[key], b[key]), f"{key} differs for one seed"
    assert not torch.equal(a["rgb"], c["rgb"])


def _surface_distance(points: torch.Tensor, scenes, b: int, f: int) -> torch.Tensor:
    """Distance of world points ``(N, 3)`` to the nearest surface of scene ``b`` at frame ``f``."""
    best = points[:, 2].abs()  # the table plane z = 0
    for m in range(scenes.kind.shape[1]):
        kind = int(scenes.kind[b, m])
        if kind not in (BOX, SPHERE, CYLINDER):
            continue
        c, yaw, size = scenes.centre[b, f, m], scenes.yaw[b, f, m], scenes.size[b, m]
        q = (points - c) @ _rot_z(math.degrees(float(yaw)))  # undo the yaw: R^T (p - c)
        if kind == SPHERE:
            d = q.norm(dim=-1) - size[0]
        elif kind == BOX:
            e = q.abs() - size
            d = e.clamp_min(0).norm(dim=-1) + e.amax(-1).clamp_max(0)
        else:
            radial = q[:, :2].norm(dim=-1) - size[0]
            axial = q[:, 2].abs() - size[2]
            e = torch.stack([radial, axial], dim=-1)
            d = e.clamp_min(0).norm(dim=-1) + e.amax(-1).clamp_max(0)
        best = torch.minimum(best, d.abs())
    return best


def test_depth_backprojects_onto_the_scene_surfaces():
    g = torch.Generator().manual_seed(11)
    scenes = sample_scenes(2, CONFIG, g)
    _, depth = render(scenes, CONFIG)
    K, R, t = (x.transpose(1, 2) for x in (scenes.K, scenes.R, scenes.t))  # (B, V, T, ...)
    X = backproject(depth, K, R, t)
    for b in range(2):
        for f in range(CONFIG.frames):
            for v in range(len(VIEW_NAMES)):
                hit = depth[b, v, f] > 0
                pts = X[b, v, f][hit]
                dist = _surface_distance(pts, scenes, b, f)
                assert dist.max() < 2e-4, (f"scene {b} frame {f} view {VIEW_NAMES[v]}: a pixel's "
                                           f"point is {dist.max():.2e} m off every surface")
                uv, z = project(X[b, v, f][None], K[b, v, f][None], R[b, v, f][None],
                                t[b, v, f][None])
                ys, xs = torch.nonzero(hit, as_tuple=True)
                centres = torch.stack([xs + 0.5, ys + 0.5], dim=-1).float()
                torch.testing.assert_close(uv[0][hit], centres, atol=1e-3, rtol=0)
                torch.testing.assert_close(z[0][hit], depth[b, v, f][hit], atol=1e-5, rtol=1e-5)


def test_ground_truth_is_cross_view_consistent_and_a_wrong_camera_is_not(clips):
    rgb, depth, K, R, t = (clips[k] for k in ("rgb", "depth", "K", "R", "t"))
    gt = cross_view_consistency(rgb, depth, K, R, t)
    assert gt.error < 0.012, f"ground-truth renders score {gt.error:.4f}, expected near 0"
    assert gt.coverage > 0.2, f"only {gt.coverage:.1%} of pixel pairs were compared"
    R_bad = R.clone()
    R_bad[:, :, 1] = R[:, :, 1] @ _rot_z(4.0)
    t_bad = t.clone()
    t_bad[:, :, 1] += torch.tensor([0.04, 0.0, 0.0])
    for name, (Rw, tw) in {"rotated": (R_bad, t), "translated": (R, t_bad)}.items():
        wrong = cross_view_consistency(rgb, depth, K, Rw, tw)
        assert wrong.error > 2 * gt.error, (f"a {name} eye-to-hand camera scores "
                                            f"{wrong.error:.4f}, ground truth {gt.error:.4f}")
    swapped = cross_view_consistency(rgb.roll(1, 0), depth, K, R, t)
    assert swapped.error > 5 * gt.error, "images of other scenes must score far worse"


def test_consistency_frames_and_errors(clips):
    rgb, depth, K, R, t = (clips[k] for k in ("rgb", "depth", "K", "R", "t"))
    one = cross_view_consistency(rgb, depth, K, R, t, frames=[1])
    one_direct = cross_view_consistency(rgb[:, :, :, 1:2], depth[:, :, 1:2], K[:, 1:2],
                                        R[:, 1:2], t[:, 1:2])
    assert one == one_direct
    with pytest.raises(ValueError, match="depth must have shape"):
        cross_view_consistency(rgb, depth[:, :, :1], K, R, t)
    with pytest.raises(ValueError, match="frames"):
        cross_view_consistency(rgb, depth, K, R, t, frames=[CONFIG.frames])
    with pytest.raises(ValueError, match="two views"):
        cross_view_consistency(rgb[:, :1], depth[:, :1], K[:, :, :1], R[:, :, :1], t[:, :, :1])


def test_pairwise_consistency_sums_to_the_overall_score(clips):
    """The (V, V) pair sums give cross_view_consistency's score; a view replaced by another
    scene's raises exactly its own row and column."""
    rgb, depth, K, R, t = (clips[k] for k in ("rgb", "depth", "K", "R", "t"))
    error_sum, pixels = pairwise_consistency(rgb, depth, K, R, t, frames=[0, 2])
    overall = cross_view_consistency(rgb, depth, K, R, t, frames=[0, 2])
    assert error_sum.shape == pixels.shape == (3, 3)
    assert torch.all(error_sum.diagonal() == 0) and torch.all(pixels.diagonal() == 0)
    assert math.isclose(float(error_sum.sum() / pixels.sum()), overall.error, rel_tol=1e-9)
    bad = rgb.clone()
    bad[:, 2] = rgb.roll(1, 0)[:, 2]
    bad_sum, bad_pixels = pairwise_consistency(bad, depth, K, R, t, frames=[0, 2])
    assert torch.equal(bad_pixels, pixels), "the pixels counted follow the geometry only"
    assert torch.allclose(bad_sum[:2, :2], error_sum[:2, :2], rtol=1e-12, atol=0)
    mean = bad_sum / pixels.clamp_min(1)
    assert mean[2, 0] > 5 * mean[1, 0] and mean[0, 2] > 5 * mean[0, 1]


def test_psnr_and_ssim_known_values():
    """PSNR of a 0.1 offset is 20 dB; SSIM of two constant images is the luminance term
    (2ab + C1) / (a^2 + b^2 + C1); identical images give inf and 1."""
    a = torch.full((2, 3, 16, 16), 0.5)
    b = torch.full((2, 3, 16, 16), 0.4)
    torch.testing.assert_close(psnr(b, a), torch.full((2,), 20.0, dtype=torch.float64))
    c1 = 0.01 ** 2
    want = (2 * 0.5 * 0.4 + c1) / (0.5 ** 2 + 0.4 ** 2 + c1)
    torch.testing.assert_close(ssim(b, a), torch.full((2,), want, dtype=torch.float64))
    x = torch.rand(4, 3, 20, 24)
    assert torch.all(psnr(x, x) == math.inf)
    torch.testing.assert_close(ssim(x, x), torch.ones(4, dtype=torch.float64))
    noisy = (x + 0.2 * torch.randn_like(x)).clamp(0, 1)
    assert torch.all(ssim(noisy, x) < 0.9) and torch.all(psnr(noisy, x) < 20)
    with pytest.raises(ValueError, match="smaller than the 11x11 SSIM window"):
        ssim(x[..., :8, :8], x[..., :8, :8])
    with pytest.raises(ValueError, match="must have one shape"):
        psnr(x, x[:1])
    with pytest.raises(TypeError, match="^pred must be a torch.Tensor"):
        ssim([1.0], x)


def test_warp_view_of_identical_cameras_is_identity(clips):
    img = clips["rgb"][:, 0, :, 0]
    depth = clips["depth"][:, 0, 0]
    cam = (clips["K"][:, 0, 0], clips["R"][:, 0, 0], clips["t"][:, 0, 0])
    warped, mask = warp_view(img, depth, depth, cam, cam)
    assert mask.float().mean() > 0.5
    diff = (warped - img).abs().amax(1)[mask]
    assert diff.max() < 1e-4, f"identity warp moved pixels by up to {diff.max():.2e}"


def test_rays_that_miss_everything_get_sky_and_zero_depth():
    config = SceneConfig(image_size=8, frames=1)
    scenes = sample_scenes(1, config, torch.Generator().manual_seed(0))
    scenes.t = scenes.t + torch.tensor([0.0, 0.0, 100.0])  # cameras 100 m back along their axes
    rgb, depth = render(scenes, config)
    miss = depth == 0
    assert miss.any() and torch.isfinite(rgb).all() and torch.isfinite(depth).all()
    sky = rgb.permute(0, 1, 3, 4, 5, 2)[miss]
    torch.testing.assert_close(sky, sky[:1].expand_as(sky), atol=1e-6, rtol=0)


def test_render_does_not_depend_on_its_chunk_size():
    """One frame per chunk, the default chunks and every frame in one chunk give the same
    pixels and depths (chunks are whole frames; a GPU takes larger ones by default)."""
    scenes = sample_scenes(2, CONFIG, torch.Generator().manual_seed(3))
    default = render(scenes, CONFIG)
    for max_elements in (1, 1 << 30):
        for name, got, want in zip(("rgb", "depth"), render(scenes, CONFIG,
                                                             max_elements=max_elements), default):
            assert torch.equal(got, want), (
                f"{name} with max_elements {max_elements}: differs by up to "
                f"{float((got - want).abs().max()):.2e}")


def test_dataset_items_are_fixed_and_collate():
    ds = SceneDataset(5, SceneConfig(image_size=16, frames=2), seed=2)
    assert len(ds) == 5
    a, b = ds[3], ds[3]
    for key in CLIP_KEYS:
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(ds[-1]["rgb"], ds[4]["rgb"])
    assert not torch.equal(ds[0]["rgb"], ds[1]["rgb"])
    with pytest.raises(IndexError):
        ds[5]
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert tuple(batch["rgb"].shape) == (2, 3, 3, 2, 16, 16)


@pytest.mark.parametrize("kwargs, match", [
    ({"image_size": 2}, "image_size"),
    ({"frames": 0}, "frames"),
    ({"min_objects": 3, "max_objects": 2}, "min_objects"),
    ({"supersample": 2}, "odd"),
    ({"max_objects": 99}, "max_objects"),
])
def test_scene_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SceneConfig(**kwargs)


def test_dct_is_orthonormal():
    for n in (1, 2, 4, 8):
        D = dct_matrix(n, dtype=torch.float64)
        torch.testing.assert_close(D @ D.T, torch.eye(n, dtype=torch.float64), atol=1e-12, rtol=0)


def test_codec_roundtrip_and_isometry(clips):
    codec = PatchCodec.fit(clips["rgb"], 4)
    z = codec.encode(clips["rgb"])
    assert tuple(z.shape) == (3, 3, 48, CONFIG.frames, 8, 8)
    assert abs(float(z.std()) - 1.0) < 1e-3
    torch.testing.assert_close(codec.decode(z), clips["rgb"], atol=2e-6, rtol=0)
    other = torch.rand_like(clips["rgb"])
    latent_sq = ((codec.encode(other) - z) ** 2).sum() * codec.scale ** 2
    pixel_sq = 4 * ((other - clips["rgb"]) ** 2).sum()
    torch.testing.assert_close(latent_sq, pixel_sq, rtol=1e-4, atol=0)
    with pytest.raises(ValueError, match="divisible"):
        codec.encode(torch.rand(1, 3, 1, 10, 12))
    with pytest.raises(ValueError, match="scale"):
        PatchCodec(4, scale=0.0)


def test_teacher_is_deterministic_with_documented_shape(clips):
    teacher = GeometryTeacher(patch_size=4, num_frequencies=5)
    assert isinstance(teacher, Teacher)
    assert teacher.feature_dim == 6 * 5 + 3
    args = dict(depth=clips["depth"], K=clips["K"], R=clips["R"], t=clips["t"])
    f1 = teacher(clips["rgb"], **args)
    f2 = GeometryTeacher(patch_size=4, num_frequencies=5)(clips["rgb"].clone(), **args)
    assert tuple(f1.shape) == (3, 3, CONFIG.frames, 8, 8, teacher.feature_dim)
    assert f1.dtype == torch.float32 and not f1.requires_grad
    assert torch.isfinite(f1).all()
    assert torch.equal(f1, f2), "the teacher must be deterministic"
    assert f1.std() > 0.1, "features should vary over the scene"
    with pytest.raises(ValueError, match="needs depth"):
        teacher(clips["rgb"])
    with pytest.raises(ValueError, match="depth must have shape"):
        teacher(clips["rgb"], depth=clips["depth"][:, :, :1], K=clips["K"], R=clips["R"],
                t=clips["t"])


def test_teacher_features_agree_across_views(clips):
    """A surface point has one teacher feature in every view: per-pixel features of view b,
    warped into view a by depth, match view a's own features."""
    teacher = GeometryTeacher(patch_size=1, num_frequencies=2)
    args = dict(depth=clips["depth"], K=clips["K"], R=clips["R"], t=clips["t"])
    feats = teacher(clips["rgb"], **args)  # (B, V, T, H, W, C)
    a, b, f = 0, 1, 0
    fa = feats[:, a, f].permute(0, 3, 1, 2)
    fb = feats[:, b, f].permute(0, 3, 1, 2)
    cam = lambda v: (clips["K"][:, f, v], clips["R"][:, f, v], clips["t"][:, f, v])  # noqa: E731
    warped, mask = warp_view(fb, clips["depth"][:, a, f], clips["depth"][:, b, f], cam(a), cam(b))
    assert mask.float().mean() > 0.2
    fourier = slice(0, 12)  # normals differ at creases under interpolation; points do not
    err = (warped - fa)[:, fourier].abs().mean(1)[mask]
    assert err.mean() < 0.05, f"teacher features disagree across views by {err.mean():.3f}"
