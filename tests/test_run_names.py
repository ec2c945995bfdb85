"""Run directory names: a non-default knob's part says which knob it is, and a run folder named the earlier way (bare
knob values) is still the run of its config, so a study resumed there neither trains it again nor reads it twice."""

from __future__ import annotations

import json

from agents_free_training.run_config import resolve_config, to_dict
from agents_free_training.run_dir import legacy_cell_name, run_folder, run_name
from agents_free_training.study import study_jobs

BASE = {"protocol": "tiny", "data_root": "data", "threads": 1}


def test_non_default_knobs_name_themselves():
    cfg = resolve_config({**BASE, "model": {"random_share": "batch", "random_dist": "uniform",
                                            "norm_numerics": "exact", "padding_scope": "backbone"}})
    assert run_name(cfg) == ("simb-visual-zeros-p1-bias-batch-numerics-exact-share-batch-dist-uniform-scope-backbone"
                             "-tiny-s0")
    assert legacy_cell_name(cfg) == "simb-visual-zeros-p1-bias-batch-exact-batch-uniform-backbone-tiny"
    default = resolve_config(BASE)
    assert run_name(default) == "simb-visual-zeros-p1-bias-batch-tiny-s0" == f"{legacy_cell_name(default)}-s0"


def test_a_legacy_named_run_folder_is_the_run_a_resumed_study_uses(tmp_path):
    share = {"model": {"random_share": "batch"}}
    _, jobs = study_jobs("E1", tmp_path, [0], {**BASE, **share}, cells=["simb-random-zeros-p1-bias"])
    assert jobs[0].name == "simb-random-zeros-p1-bias-batch-share-batch-tiny-s0"  # nothing there: the new name
    legacy = tmp_path / "runs" / "simb-random-zeros-p1-bias-batch-batch-tiny-s0"
    legacy.mkdir(parents=True)
    (legacy / "config.json").write_text(json.dumps({"config": to_dict(jobs[0].cfg)}))
    _, jobs = study_jobs("E1", tmp_path, [0], {**BASE, **share}, cells=["simb-random-zeros-p1-bias"])
    assert jobs[0].run_dir == legacy and jobs[0].job_dir == tmp_path / "jobs" / legacy.name
    assert run_folder(tmp_path / "runs", resolve_config(BASE)) == tmp_path / "runs" / run_name(resolve_config(BASE))
