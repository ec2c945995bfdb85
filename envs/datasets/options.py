"""The fixed choice lists of the dataset options, in a module that imports neither warp nor torch, so the `simb`
parser can offer them without loading the simulator."""

GENERATE_EXECUTORS = ("local", "ray")
"""How dataset chunks are mapped to workers: local worker processes, or Ray tasks (the `cluster` extra)."""
