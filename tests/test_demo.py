"""The training demo (``python -m paiworld.demo``): a tiny run end to end, its flags, its loss."""
from __future__ import annotations

import importlib.util
import json
import math
import os

import pytest
import torch

from paiworld import demo
from paiworld.nn import Cameras, MultiViewDiT, MultiViewDiTConfig, flow_matching_loss

TINY = ["--steps", "3", "--batch-size", "2", "--frames", "2", "--image-size", "16",
        "--dim", "32", "--depth", "2", "--heads", "2", "--train-clips", "3",
        "--eval-clips", "1", "--sample-steps", "2", "--warmup", "1", "--device", "cpu",
        "--quiet"]

HAS_MATPLOTLIB = importlib.util.find_spec("matplotlib") is not None


def test_tiny_run_writes_checkpoint_metrics_and_plots(tmp_path):
    out = tmp_path / "run"
    summary = demo.main(TINY + ["--out", str(out)])
    assert summary["out_dir"] == str(out)
    for key in ("final_loss", "final_flow", "final_repa_spatial", "final_repa_temporal",
                "consistency_samples", "consistency_ground_truth", "sample_l1",
                "tokens_per_second"):
        assert math.isfinite(summary[key]), f"{key} = {summary[key]}"
    assert summary["final_loss"] == pytest.approx(
        summary["final_flow"] + 0.5 * (summary["final_repa_spatial"]
                                       + summary["final_repa_temporal"]), rel=1e-5)
    assert summary["consistency_ground_truth"] < 0.05

    ckpt = torch.load(summary["checkpoint"], map_location="cpu", weights_only=True)
    assert {"model", "repa", "optimizer", "scheduler", "model_config", "codec"} <= set(ckpt)
    model = MultiViewDiT(MultiViewDiTConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    assert ckpt["model_config"]["repa_layer"] is not None
    assert len(ckpt["optimizer"]["state"]) > 0, "the optimizer state must be saved after steps"

    with open(summary["metrics"]) as f:
        metrics = json.load(f)
    assert metrics["history"]["step"] == [1, 2, 3]
    assert len(metrics["history"]["repa_temporal"]) == 3
    assert metrics["summary"]["checkpoint"] == summary["checkpoint"]

    if HAS_MATPLOTLIB:
        for key in ("loss_plot", "samples_plot"):
            with open(summary[key], "rb") as f:
                assert f.read(8) == b"\x89PNG\r\n\x1a\n", f"{key} is not a PNG"
    else:
        assert summary["loss_plot"] is None and summary["samples_plot"] is None


def test_ablation_run_without_cross_view_repa_or_matplotlib(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo.plots, "_load_pyplot", lambda: None)  # as if matplotlib were missing
    argv = [a for a in TINY if a != "--quiet"] + ["--no-cross-view", "--no-repa",
                                                  "--context-frames", "0",
                                                  "--out", str(tmp_path)]
    summary = demo.main(argv)
    assert summary["final_repa_spatial"] is None and summary["final_repa_temporal"] is None
    assert summary["final_loss"] == pytest.approx(summary["final_flow"])
    ckpt = torch.load(summary["checkpoint"], map_location="cpu", weights_only=True)
    assert ckpt["model_config"]["cross_view_layers"] == ()
    assert ckpt["model_config"]["spatial_concat_period"] == 0
    assert ckpt["repa"] is None
    printed = capsys.readouterr()
    assert "3/3" in printed.out and "tok/s" in printed.out, "the progress bar should report"
    assert "cross-view consistency" in printed.out and "ground truth" in printed.out
    assert summary["loss_plot"] is None and summary["samples_plot"] is None
    assert "matplotlib is not installed" in printed.err
    assert not list(tmp_path.glob("*.png"))
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "metrics.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--steps", "0"], "--steps: must be >= 1"),
    (["--batch-size", "two"], "--batch-size: expected an integer"),
    (["--image-size", "20"], "multiple of 8"),
    (["--image-size", "8"], "--image-size: must be >= 16"),
    (["--dim", "30", "--heads", "4"], "multiple of --heads"),
    (["--dim", "24", "--heads", "4"], "multiple of 4 and at least 8"),
    (["--frames", "2", "--context-frames", "2"], "at least one frame"),
    (["--lr", "-1"], "--lr: must be a positive"),
    (["--device", "tpu"], "invalid choice"),
    (["--preset", "tpu"], "--preset: invalid choice"),
    (["--preset", "gpu", "--context-frames", "8"], "at least one frame"),
    (["--no-such-flag"], "unrecognized arguments"),
])
def test_bad_flags_exit_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        demo.parse_args(argv)
    assert err.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_without_cuda_is_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        demo.parse_args(["--device", "cuda"])
    assert "CUDA is not available" in capsys.readouterr().err


def test_default_device_and_run_dir(tmp_path, monkeypatch):
    args = demo.parse_args([])
    assert args.device == ("cuda" if torch.cuda.is_available() else "cpu")
    assert args.cross_view and args.repa
    monkeypatch.chdir(tmp_path)
    first, second = demo._run_dir(None), demo._run_dir(None)
    assert first != second and all(os.path.isdir(p) for p in (first, second))
    assert os.path.dirname(first) == "runs"


def test_presets_set_sizes_and_explicit_flags_win():
    """``--preset gpu`` sets its sizes (and passes the cross-checks); a flag given explicitly
    overrides the preset, in either order; ``cpu`` is the parser's defaults."""
    from paiworld.demo.cli import PRESETS

    assert vars(demo.parse_args(["--preset", "cpu"])) == vars(demo.parse_args([]))
    gpu = demo.parse_args(["--preset", "gpu"])
    for name, value in PRESETS["gpu"].items():
        assert getattr(gpu, name) == value, f"--preset gpu: {name} = {getattr(gpu, name)}"
    for argv in (["--preset", "gpu", "--steps", "7"], ["--steps", "7", "--preset", "gpu"]):
        args = demo.parse_args(argv)
        assert args.steps == 7 and args.dim == PRESETS["gpu"]["dim"], argv


def test_lr_schedule_warms_up_then_decays():
    total, warmup = 100, 10
    factors = [demo.lr_factor(s, warmup, total) for s in range(total)]
    assert factors[0] == pytest.approx(0.1)
    assert factors[warmup - 1] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(factors[:warmup - 1], factors[1:warmup]))
    assert all(a >= b for a, b in zip(factors[warmup:], factors[warmup + 1:]))
    assert demo.lr_factor(total, warmup, total) == pytest.approx(0.1)
    assert demo.lr_factor(0, 0, total) == pytest.approx(1.0)


def _tiny_model_inputs(B=2, V=3, C=12, T=3, h=4, w=4):
    torch.manual_seed(0)
    config = MultiViewDiTConfig(latent_channels=C, patch_size=1, dim=32, depth=2, num_heads=2,
                                cross_view_layers=(1,), spatial_concat_period=0, text_dim=5,
                                time_embed_dim=16, repa_layer=0)
    model = MultiViewDiT(config)
    # Non-zero output layer so the velocity depends on the input.
    torch.nn.init.normal_(model.final_linear.weight, std=0.1)
    K = torch.tensor([[4.0, 0, 2], [0, 4.0, 2], [0, 0, 1]]).expand(B, T, V, 3, 3)
    R = torch.eye(3).expand(B, T, V, 3, 3)
    t = torch.tensor([0.0, 0.0, 1.0]).expand(B, T, V, 3)
    kwargs = dict(text=torch.randn(B, 5), cameras=Cameras(K, R, t, (h, w)))
    return model, torch.randn(B, V, C, T, h, w), kwargs


def test_context_flow_loss_without_context_is_flow_matching_loss():
    model, z0, kwargs = _tiny_model_inputs()
    ours = demo.context_flow_loss(model, z0, context_frames=0,
                                  generator=torch.Generator().manual_seed(5), **kwargs)
    theirs = flow_matching_loss(model, z0, generator=torch.Generator().manual_seed(5), **kwargs)
    torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=0)


def test_context_frames_are_clean_inputs_and_out_of_the_loss():
    model, z0, kwargs = _tiny_model_inputs()
    seen = {}

    def spy(z, s, **kw):
        seen["z"] = z
        out = model(z, s, **kw)
        seen["v"] = out
        out.retain_grad()
        return out

    loss = demo.context_flow_loss(spy, z0, context_frames=1,
                                  generator=torch.Generator().manual_seed(1), **kwargs)
    assert torch.equal(seen["z"][:, :, :, :1], z0[:, :, :, :1]), "context frames must be clean"
    assert not torch.equal(seen["z"][:, :, :, 1:], z0[:, :, :, 1:]), "other frames are noised"
    loss.backward()
    grad = seen["v"].grad
    assert grad[:, :, :, :1].abs().max() == 0, "context frames must not enter the loss"
    assert grad[:, :, :, 1:].abs().max() > 0
