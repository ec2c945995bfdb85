"""simb datasets, in one place: the format (format.py), writing with chunks, shards, resume and force (write.py) and
its executors (executors.py), reading (read.py), verifying (verify.py), pictures (show.py), the RPIN export
(export_rpin.py) and the training-window sources that read datasets or roll out the env (window_sources.py).

Import the modules themselves (`from envs.datasets.write import generate_dataset`): this package imports nothing
itself, so the `simb` parser can read `envs.datasets.options` without loading torch.
"""
