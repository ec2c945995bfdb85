"""The README's Python quick start runs as written (rollout, training, evaluation, prediction and its plot), and
`simb predict` writes the same pixel trajectories as the Python function."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from agents_free_training.cli import main
from agents_free_training.predict import load_run, pixel_boxes, predict_trajectories
from agents_free_training.windows import normalise_boxes
from envs.datasets.read import read_video

ROOT = Path(__file__).resolve().parents[1]


def test_pixel_boxes_invert_the_models_normalisation():
    px = torch.tensor([[3.0, 10.5, 7.0, 14.5], [60.0, 1.0, 64.0, 5.0]])
    assert torch.allclose(pixel_boxes(normalise_boxes(px, 64, 96), 64, 96), px, atol=1e-5)


def test_the_readme_quick_start_runs_and_predict_agrees_with_it(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert len(blocks) == 3, "the quick start's rollout, training and prediction blocks"
    code = "import matplotlib\nmatplotlib.use('Agg')\n" + "\n".join(blocks)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TQDM_DISABLE": "1"}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    run_dir = tmp_path / "runs" / "quick"
    assert (run_dir / "results.json").exists() and (tmp_path / "prediction.png").stat().st_size > 5_000
    # The command writes, for the dataset's first window (video 0's first frames), what the function gives.
    test_data = next((tmp_path / "data").glob("*test*"))
    assert main(["predict", str(run_dir), "--data", str(test_data), "--out", str(tmp_path / "p.npz"), "--steps", "20"]) == 0
    saved = np.load(tmp_path / "p.npz")
    assert saved["boxes"].shape == saved["true_boxes"].shape and saved["centres"].shape[1:] == (20, 3, 2)
    assert saved["video"][0] == 0 and saved["start"][0] == 0
    run = load_run(run_dir)
    t_ref = run.config.t_ref
    video = read_video(test_data, 0)
    pred = predict_trajectories(run, torch.from_numpy(video["pixels"][None, :t_ref].copy()),
                                torch.from_numpy(video["boxes"][None, :t_ref].copy()), 20)
    np.testing.assert_allclose(saved["centres"][0], pred.centres[0].numpy(), rtol=0, atol=1e-5)


def test_predict_dataset_draws_random_maps_as_one_evaluation_pass(tmp_path):
    """A reseed per batch gave every batch the first batch's `random` maps; the evaluator reseeds once a pass."""
    from agents_free_training.batches import ensure_dataset
    from agents_free_training.predict import predict_dataset
    from agents_free_training.run_config import resolve_config
    from agents_free_training.trainer import Trainer

    data_root = tmp_path / "data"
    cfg = resolve_config({"protocol": "tiny", "steps": 2, "data_root": str(data_root), "threads": 1,
                          "model": {"hourglass_input": "random"}})
    Trainer(cfg, tmp_path / "run", progress=False).run()
    run = load_run(tmp_path / "run")
    test_data = ensure_dataset(cfg, "test", progress=False)
    whole = predict_dataset(run, test_data, tmp_path / "a.npz", batch_size=1024)
    batched = predict_dataset(run, test_data, tmp_path / "b.npz", batch_size=2)
    assert whole["boxes"].shape[0] > 2
    np.testing.assert_allclose(batched["boxes"], whole["boxes"], rtol=0, atol=1e-4)
