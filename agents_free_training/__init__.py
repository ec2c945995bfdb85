"""RPCIN position-encoding study: model, training, evaluation, probe, study and the `simb` command line.

Layout, lowest layer first (each module imports only from modules above it in this list, and from envs/kernels):
- errors, seeds: the layer's error type; every random stream and how its seed is derived.
- cli_choices: the options' fixed choice lists (import-light, for the parser).
- study_tables: the study's table cells as text from summary.json rows (import-light, for the findings command).
- model_config: the study's knobs.   norms: every normalisation layer (exact numerics, synchronised over
  processes, precise BatchNorm statistics).   model: RPCIN.
- run_config: TrainConfig (validates itself), the named protocols, resolve_config (the one path a knob takes).
- windows: frames -> model input, box normalisation, flips, split_window.
- objective: the loss and its schedules.   run_dir: a run's files, its name, loading its model.
- batches: the dataset cache, training batches (pure functions of the step), evaluation windows.
- distributed: one run on K processes (torchrun): sharded random maps, the --nproc launcher.
- contacts: wall and bar contacts read from velocities, P1 by ball class (contact, free, rest).
- trainer (train_step, Trainer), evaluate (P1/P2), probe (ridge read-out of position).
- flops: a model's counted FLOPs per training sample and evaluation window, and its parameters.
- scaling_fit: P1(N) = c + a N^(-b) by least squares, and its bootstrap over points and seeds.
- study_executors: one job per (cell, seed) under a lock, run in this process or as Ray tasks (optional extra).
- figure_data: what the pictures of models show.   plots: every figure, drawn from what it is handed.
- study: E1-E5 cells and reports.   learning_curve: P1 against training steps.
- scaling: scaling studies (samples seen, training scenes, width): points as study jobs, fits, report.
- demo: the README's quick job.   findings: results/README.md's tables, index and study figure from the committed
  files.
- cli/: the command line: parsers (one function per subcommand; light imports only, so --help is instant),
  entry (main), config_flags (flags from the config dataclasses), commands (what each subcommand does, imported
  once a command runs).
"""
