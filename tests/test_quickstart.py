"""The Python quick start (examples/quickstart.py) and `simb predict`: train, evaluate, predict pixel trajectories."""

from __future__ import annotations

import importlib.util

import numpy as np
import torch

from agents_free_training.cli import main
from agents_free_training.predict import load_run, pixel_boxes, predict_trajectories
from agents_free_training.windows import normalise_boxes


def test_pixel_boxes_invert_the_models_normalisation():
    px = torch.tensor([[3.0, 10.5, 7.0, 14.5], [60.0, 1.0, 64.0, 5.0]])
    assert torch.allclose(pixel_boxes(normalise_boxes(px, 64, 96), 64, 96), px, atol=1e-5)


def test_the_quickstart_trains_evaluates_predicts_and_plots(tmp_path, repo_root, capsys):
    spec = importlib.util.spec_from_file_location("quickstart", repo_root / "examples" / "quickstart.py")
    quickstart = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(quickstart)
    out = quickstart.quickstart(str(tmp_path), steps=4)
    assert "P1 " in capsys.readouterr().out and out["plot"].stat().st_size > 1000
    assert out["prediction"].centres.shape == (1, 20, 3, 2)
    # The command writes the same numbers for the dataset's windows as the function gives.
    test_data = next((tmp_path / "data").glob("*test*"))
    assert main(["predict", str(tmp_path / "run"), "--data", str(test_data), "--out", str(tmp_path / "p.npz"),
                 "--steps", "20"]) == 0
    saved = np.load(tmp_path / "p.npz")
    assert saved["boxes"].shape == saved["true_boxes"].shape and saved["centres"].shape[1:] == (20, 3, 2)
    assert saved["video"][0] == 0 and saved["start"][0] == 0
    np.testing.assert_allclose(saved["centres"][0], out["prediction"].centres[0].numpy(), rtol=0, atol=1e-5)
    run = load_run(tmp_path / "run")
    first = predict_trajectories(run, torch.zeros(2, 4, 64, 64, 3, dtype=torch.uint8), torch.full((2, 4, 3, 4), 8.0), 5)
    assert first.boxes.shape == (2, 5, 3, 4)
