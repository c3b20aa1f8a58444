"""The ablation experiment (``python -m paiworld.experiments.ablation``) and what it rests on:
the context-view task of the demo's loss and sampler, the per-view scores, and the 2 x 2 grid
end to end at the CPU smoke size."""
from __future__ import annotations

import json
import math

import pytest
import torch

from paiworld import demo
from paiworld.data import SceneConfig, generate_clips
from paiworld.demo.scores import view_scores
from paiworld.experiments import ablation
from paiworld.experiments import ablation_report as report
from tests.test_demo import _tiny_model_inputs


def test_context_view_is_clean_and_out_of_the_loss():
    """With a context view its whole clip (and every view's first frame) is given clean and
    takes no part in the loss; the other views' later frames are noised and scored. The loss
    is the mean over the generated elements."""
    model, z0, kwargs = _tiny_model_inputs()
    seen = {}

    def spy(z, s, **kw):
        seen["z"] = z
        seen["v"] = out = model(z, s, **kw)
        out.retain_grad()
        return out

    loss = demo.context_flow_loss(spy, z0, context_frames=1, context_view=1,
                                  generator=torch.Generator().manual_seed(3), **kwargs)
    z = seen["z"]
    assert torch.equal(z[:, 1], z0[:, 1]), "the context view's clip must be clean"
    assert torch.equal(z[:, :, :, :1], z0[:, :, :, :1]), "first frames must be clean"
    for v in (0, 2):
        assert not torch.equal(z[:, v, :, 1:], z0[:, v, :, 1:]), f"view {v} must be noised"
    loss.backward()
    grad = seen["v"].grad
    assert grad[:, 1].abs().max() == 0 and grad[:, :, :, :1].abs().max() == 0, \
        "the context must not enter the loss"
    assert grad[:, [0, 2], :, 1:].abs().min() > 0
    gen = torch.Generator().manual_seed(3)
    torch.rand(z0.shape[0], generator=gen)  # the flow times come first from the generator
    noise = torch.randn(z0.shape, generator=gen)
    err = (seen["v"].detach() - (noise - z0)).square()[:, [0, 2], :, 1:]
    torch.testing.assert_close(loss.detach(), err.mean(), rtol=1e-6, atol=0)


def test_view_scores_of_the_ground_truth_and_of_noise():
    """The ground truth scores PSNR inf, SSIM 1 and near-zero consistency; noise on one view
    worsens that view's scores most; the context view is left out of the scored views."""
    clips = generate_clips(2, SceneConfig(image_size=32, frames=3),
                           torch.Generator().manual_seed(0))
    rgb, depth, K, R, t = (clips[k] for k in ("rgb", "depth", "K", "R", "t"))
    truth = view_scores(rgb, rgb, depth, K, R, t, frames=[1, 2], context_view=0)
    assert truth["views"] == [1, 2]
    assert truth["psnr"]["mean"] == math.inf and truth["ssim"]["mean"] == pytest.approx(1.0)
    assert truth["consistency"]["mean"] < 0.012 and truth["context_consistency"]["mean"] < 0.012
    noisy = rgb.clone()
    noisy[:, 2] = (rgb[:, 2] + 0.2 * torch.randn_like(rgb[:, 2])).clamp(0, 1)
    scores = view_scores(noisy, rgb, depth, K, R, t, frames=[1, 2], context_view=None)
    assert scores["views"] == [0, 1, 2] and scores["context_consistency"] is None
    psnr, cons = scores["psnr"]["per_view"], scores["consistency"]["per_view"]
    assert psnr[0] == psnr[1] == math.inf and psnr[2] < 25
    assert cons[2] > 3 * truth["consistency"]["mean"] and cons[2] > max(cons[0], cons[1])
    assert scores["ssim"]["per_view"][2] < 0.9


def _record(row: str, seed: int, value: float) -> dict:
    return {"row": row, "seed": seed, "consistency": value, "context_consistency": value / 2,
            "psnr": 20.0 + value, "ssim": None, "out_dir": f"/nonexistent/{row}/{seed}"}


def test_summary_and_table_give_mean_and_spread_per_row(tmp_path):
    """Means and sample standard deviations over the seeds; a metric no run has is left out
    of the row and shown as '-' in the table."""
    records = [_record(row, seed, value) for row, _, _ in ablation.ROWS
               for seed, value in enumerate((1.0, 2.0, 4.0))]
    table = ablation.summarize(records)
    flat = table["flat"]
    assert flat["consistency"]["mean"] == pytest.approx(7 / 3)
    assert flat["consistency"]["std"] == pytest.approx(math.sqrt(7 / 3))
    assert flat["consistency"]["values"] == [1.0, 2.0, 4.0] and "ssim" not in flat
    truth = {"consistency": 0.005, "context_consistency": 0.006, "psnr": math.inf, "ssim": 1.0}
    meta = {"preset": "cpu", "seeds": 3, "device": "cpu", "seconds": 1.0}
    text = open(report.write_table(str(tmp_path), table, truth, meta)).read()
    assert "| flat | 2.3333 ± 1.5275 | 1.1667 ± 0.7638 | 22.3333 ± 1.5275 | - |" in text
    assert "| ground truth | 0.0050 | 0.0060 | inf | 1.0000 |" in text


@pytest.mark.slow
def test_cpu_preset_runs_the_grid_and_writes_the_report(tmp_path, capsys):
    """The CPU preset end to end: 4 rows x 3 seeds of the demo's view task on the flat
    backbone, every run scored, the table, chart and side-by-side samples written."""
    result = ablation.main(["--preset", "cpu", "--out", str(tmp_path), "--quiet"])
    records = result["records"]
    assert [(r["row"], r["seed"]) for r in records] == [
        (row, seed) for seed in range(3) for row, _, _ in ablation.ROWS]
    for r in records:
        assert all(math.isfinite(r[key]) for key in ("consistency", "context_consistency",
                                                     "psnr", "ssim")), r
        assert len(r["psnr_per_view"]) == 2, "the context view is not scored"
        config = json.load(open(f"{r['out_dir']}/metrics.json"))["model_config"]
        assert config["flat_views"], "every row runs on the flat backbone"
        assert (config["cross_view_layers"] != []) == r["row"].startswith("+CVA")
        assert (config["repa_layer"] is not None) == r["row"].endswith("REPA")
    assert result["ground_truth"]["consistency"] < 0.02
    saved = json.load(open(result["files"]["results"]))
    assert saved["meta"]["preset"] == "cpu" and len(saved["records"]) == 12
    assert len((tmp_path / "records.jsonl").read_text().splitlines()) == 12
    assert "| +CVA+REPA |" in capsys.readouterr().out
    for name in ("chart", "samples"):
        assert result["files"][name] is not None and (tmp_path / f"{name}.png").exists()


def test_a_grid_cut_short_continues_where_it_stopped(tmp_path, monkeypatch):
    """Runs already in records.jsonl are kept, not rerun; runs of another preset there are an
    error that names the file."""
    trained = []

    def fake_demo(argv):
        seed, out = argv[argv.index("--seed") + 1], argv[argv.index("--out") + 1]
        trained.append((out, seed))
        if len(trained) == 5:
            raise KeyboardInterrupt  # the grid cut short during its fifth run
        score = {key: {"mean": float(len(trained)), "per_view": [1.0]}
                 for key, _, _ in report.METRICS}
        return {"view_scores": {"samples": score, "ground_truth": score},
                "train_seconds": 1.0, "final_flow": 0.5, "out_dir": out}

    monkeypatch.setattr(ablation.demo, "main", fake_demo)
    with pytest.raises(KeyboardInterrupt):
        ablation.run_grid("cpu", 2, str(tmp_path), log=lambda *a: None)
    assert len((tmp_path / "records.jsonl").read_text().splitlines()) == 4
    records, truth = ablation.run_grid("cpu", 2, str(tmp_path), log=lambda *a: None)
    assert len(trained) == 5 + 4, "only the four unfinished runs train again"
    assert [(r["row"], r["seed"]) for r in records] == [
        (row, seed) for seed in range(2) for row, _, _ in ablation.ROWS]
    assert [r["consistency"] for r in records[:4]] == [1.0, 2.0, 3.0, 4.0]
    assert truth["consistency"] == 1.0
    with pytest.raises(ValueError, match="records.jsonl holds runs of preset"):
        ablation.run_grid("gpu", 2, str(tmp_path))
