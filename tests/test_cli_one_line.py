"""Bad input to train --config, probe --out and generate --shard: one line and exit 2, checked before any work."""

from __future__ import annotations

import json

import pytest

from agents_free_training.cli import main


def one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"simb {command}: error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("config, says", [
    ({"config": 5}, "needs a dict of TrainConfig fields"),
    ({"config": [1, 2]}, "needs a dict of TrainConfig fields"),
    ({"model": {}, "preset": {"a": 1}}, "--preset {'a': 1}: not one of simb"),
    ({"model": {}, "protocol": ["tiny"]}, "--protocol ['tiny']: not one of paper"),
])
def test_a_config_file_with_a_value_of_the_wrong_kind_is_one_line(config, says, tmp_path, capsys):
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    assert main(["train", "--config", str(path), "--print-config"]) == 2
    assert says in one_error_line(capsys, "train")


def test_a_model_entry_that_is_not_a_dict_is_refused():
    from agents_free_training.errors import StudyError
    from agents_free_training.run_config import resolve_config

    with pytest.raises(StudyError, match="model=5: must be a dict of ModelConfig fields"):
        resolve_config({"protocol": "tiny", "model": 5})


@pytest.mark.parametrize("out, says", [(".", "is a directory"), ("missing/x.json", "its folder 'missing' does not exist")])
def test_probe_checks_its_out_file_before_computing(out, says, tmp_path, capsys, monkeypatch):
    import agents_free_training.cli.commands as commands

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(commands, "probe_grid", lambda *a, **kw: pytest.fail("computed before checking --out"))
    assert main(["probe", "--out", out]) == 2
    assert f"--out {out!r}: {says}" in one_error_line(capsys, "probe")


@pytest.mark.parametrize("shard", ["²/3", "1/٣", "１/2"])
def test_a_shard_in_other_digits_than_ascii_is_one_line(shard, tmp_path, capsys):
    assert main(["generate", "--shard", shard, "--videos", "2", "--frames", "3", "--out", str(tmp_path / "d")]) == 2
    assert f"--shard {shard!r}: must be I/N" in one_error_line(capsys, "generate")
    assert not (tmp_path / "d").exists()


def test_messages_name_the_flags_typed_not_library_fields(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    tiny = ["--protocol", "tiny", "--threads", "1", "--steps", "1", "--quiet"]
    assert main(["train", *tiny, "--data-root", "afile", "--run-dir", "r"]) == 2
    line = one_error_line(capsys, "train")
    assert line.startswith("simb train: error: --data-root 'afile': cannot hold the dataset cache") and "out_dir" not in line

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"protocol": "tiny", "steps": 99}}))
    assert main(["train", *tiny, "--data-root", "data", "--run-dir", str(run)]) == 2
    line = one_error_line(capsys, "train")
    assert "holds a run with another configuration" in line and line.endswith("or --force to start over there"), line
    (run / "config.json").write_text("{cut")
    assert main(["train", *tiny, "--data-root", "data", "--run-dir", str(run)]) == 2
    line = one_error_line(capsys, "train")
    assert line.endswith("restore it, or start over there with --force") and "force=True" not in line, line

    (tmp_path / "study").mkdir()
    assert main(["study", "--experiment", "curve", "--out", "study", "--seeds", "0", "--protocol", "tiny"]) == 2
    line = one_error_line(capsys, "study")
    assert line.startswith("simb study: error: --out 'study': has no runs/ folder, and no --runs was given"), line
