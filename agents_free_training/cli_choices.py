"""The fixed choice lists of the study layer's options, in a module that imports nothing heavy.

The `simb` parser offers these as `choices=`; keeping them here (no torch, warp, torchrl or matplotlib) lets
`simb --help` and argument errors answer at once. The modules that act on a choice import its list from here.
"""

EXPERIMENTS = ("E1", "E2", "E3", "E4", "E5")
"""The study's experiments (agents_free_training.study builds their cells)."""

STUDY_EXECUTORS = ("local", "ray")
"""local: one run after another in this process (the default); ray: one Ray task per run."""

LOGGERS = ("none", "csv", "tensorboard", "wandb", "mlflow")
"""What `--logger` accepts; csv needs nothing beyond simb's own packages."""

PROBE_SOURCES = ("features", "hourglass_output", "hourglass_input")
"""Which map the probe pools: the backbone's features, the hourglass's output, or its input."""

NORM_STATISTICS = ("calibrated", "running")
"""BatchNorm statistics in the probe's eval-mode passes: recomputed from probe batches, or the model's own."""

SCALING_AXES = ("samples", "scenes", "width")
"""What a scaling study varies: training steps (samples seen), distinct training scenes, or the backbone's width."""
