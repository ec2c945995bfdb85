"""`simb export --format rpin`: the published RPIN SimB layout, read back with hickle and with a loader written
from the format's description, equal to the source dataset frame for frame and box for box."""

from __future__ import annotations

import pickle
import sys
from glob import glob

import numpy as np
import pytest

from agents_free_training.cli import main
from kernels import preset
from envs.datasets.export_rpin import export_rpin
from envs.datasets.read import dataset_meta, read_videos
from envs.datasets.write import generate_dataset
from kernels.simb_errors import SimbError

VIDEOS, FRAMES = 16, 12


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "simb"
    return generate_dataset(root, preset("simb"), "simb", "test", videos=VIDEOS, frames=FRAMES, seed=3,
                            progress=False)


def rpin_preload(data_root, split):
    """What RPIN's SimB loader holds with PRELOAD_TO_MEMORY, from the layout's description: the hickle file's X and
    y, and the boxes [V, T, N, 5] from the <video>.pkl beside each sorted <video>/ folder."""
    import hickle

    data = hickle.load(f"{data_root}/{split}.hkl")
    videos = sorted(glob(f"{data_root}/{split}/*/"))
    boxes = np.zeros(data["y"].shape[:3] + (5,))
    for i, v in enumerate(videos):
        with open(v[:-1] + ".pkl", "rb") as f:
            boxes[i] = pickle.load(f)
    return data, videos, boxes


def test_the_export_reads_back_equal_to_its_source(tmp_path, dataset):
    pytest.importorskip("hickle")
    hkl = export_rpin(dataset, tmp_path / "simb", chunk_videos=5)  # 4 chunks, the last one short
    assert hkl == tmp_path / "simb" / "test.hkl"
    data, videos, boxes = rpin_preload(tmp_path / "simb", "test")
    src = read_videos(dataset, 0, VIDEOS, ("pixels", "position", "boxes"))
    H, W, N, r = 64, 64, 3, preset("simb").radius
    assert data["X"].shape == (VIDEOS, FRAMES, H, W, 3) and data["X"].dtype == np.float32
    assert 0 <= data["X"].min() and data["X"].max() <= 1
    np.testing.assert_array_equal(np.rint(data["X"] * 255).astype(np.uint8), src["pixels"])
    assert data["y"].shape == (VIDEOS, FRAMES, N, 2) and data["r"].shape == (VIDEOS, N)
    np.testing.assert_array_equal(data["y"][..., 0], src["position"][..., 1])  # row = the dataset's y
    np.testing.assert_array_equal(data["y"][..., 1], src["position"][..., 0])
    assert (data["r"] == r).all()
    assert [v.split("/")[-2] for v in videos] == [f"{i:05d}" for i in range(VIDEOS)]
    np.testing.assert_array_equal(boxes[..., 0], np.broadcast_to(np.arange(N), (VIDEOS, FRAMES, N)))
    np.testing.assert_array_equal(boxes[..., 1:], src["boxes"])
    # The preparation script's boxes from y and r: (x1, y1, x2, y2) = (col - r, row - r, col + r, row + r).
    y = data["y"]
    prepared = np.stack([y[..., 1] - r, y[..., 0] - r, y[..., 1] + r, y[..., 0] + r], -1)
    np.testing.assert_allclose(prepared, src["boxes"], atol=1e-4)


def test_an_export_is_not_overwritten_without_force(tmp_path, dataset):
    pytest.importorskip("hickle")
    export_rpin(dataset, tmp_path, split="val")
    with pytest.raises(SimbError, match="already holds val.hkl; use force"):
        export_rpin(dataset, tmp_path, split="val")
    (tmp_path / "val" / "notes.txt").write_text("mine")
    with pytest.raises(SimbError, match="holds files an export does not write \\(notes.txt\\)"):
        export_rpin(dataset, tmp_path, split="val", force=True)


def test_a_forced_export_stopped_midway_reads_as_unfinished_and_the_plain_command_finishes_it(tmp_path, dataset,
                                                                                                 monkeypatch):
    """A forced re-export replaced the folder first and the .hkl last: stopped between, the old .hkl stood beside
    half of the new annotations, an export that looked finished."""
    pytest.importorskip("hickle")
    import envs.datasets.export_rpin as export_mod

    export_rpin(dataset, tmp_path, split="val")

    def stops(*args, **kwargs):
        raise KeyboardInterrupt  # a kill midway, after the folder was emptied

    monkeypatch.setattr(export_mod, "read_videos", stops)
    with pytest.raises(KeyboardInterrupt):
        export_rpin(dataset, tmp_path, split="val", force=True)
    assert not (tmp_path / "val.hkl").exists()
    monkeypatch.undo()
    export_rpin(dataset, tmp_path, split="val")  # unfinished: replaced without force
    videos = dataset_meta(dataset)["videos"]
    assert (tmp_path / "val.hkl").exists() and len(glob(str(tmp_path / "val" / "*.pkl"))) == videos


def test_without_hickle_the_command_says_which_extra_to_install(tmp_path, dataset, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "hickle", None)  # an import of it fails, as where it is not installed
    code = main(["export", "--format", "rpin", str(dataset), str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err == "simb export: error: --format 'rpin': needs the hickle package (pip install -e .[rpin])\n"
    assert not (tmp_path / "out").exists()
