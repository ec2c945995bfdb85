"""BilliardsEnv with TorchRL's habits: batched envs over disjoint scenes, image transforms on
`pixels`, no private TorchRL or tensordict API in the envs layer, and docstring examples that run."""

from __future__ import annotations

import doctest
import functools
import inspect
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import CatFrames, Compose, EnvBase, Resize, SerialEnv, ToTensorImage, TransformedEnv
from torchrl.envs.utils import check_env_specs

import envs
from envs import BilliardsEnv, PassivePolicy
from envs import billiards_env
from envs.datasets import window_sources
from kernels import preset
from kernels.videos import render_videos

ENVS_DIR = Path(envs.__file__).parent
FRAME_KEYS = ("pixels", "boxes", "position", "velocity", "ball_mask")


def assert_same_bytes(a: torch.Tensor, b: torch.Tensor, what: str = "") -> None:
    assert a.shape == b.shape and a.dtype == b.dtype, (what, a.shape, b.shape)
    assert torch.equal(a.contiguous().view(torch.uint8), b.contiguous().view(torch.uint8)), what


def generator_frames(rollout, workers: int, per_worker: int) -> dict[str, torch.Tensor]:
    """Frames 0..T of a batched rollout [W, S, T], as [W * S, T + 1] in scene order."""
    out = {}
    for key in FRAME_KEYS:
        frames = torch.cat([rollout[key], rollout["next", key][:, :, -1:]], 2)  # [W, S, T + 1, ...]
        out[key] = frames.reshape(workers * per_worker, *frames.shape[2:])
    return out


# --------------------------------------------------------------------------------------------------
# Batched envs: disjoint scene ranges, the generator's bytes
def test_default_serial_env_repeats_the_scenes_in_every_worker():
    # What the helper is for: TorchRL's default construction gives each worker the same scenes.
    env = SerialEnv(2, functools.partial(BilliardsEnv, "simb", num_scenes=2, max_steps=3))
    td = env.reset()
    assert torch.equal(td["position"][0], td["position"][1])
    env.close()


@pytest.mark.parametrize("split", ["train", "test"])
def test_make_parallel_env_serial_equals_generator_bytes(split):
    from envs import make_parallel_env

    W, S, T, seed = 3, 2, 6, 17
    env = make_parallel_env("simb-split", num_workers=W, scenes_per_worker=S, seed=seed, split=split, serial=True, max_steps=T)
    try:
        r = env.rollout(T, PassivePolicy(env), break_when_any_done=False)
    finally:
        env.close()
    assert r.batch_size == (W, S, T)
    assert r["scene_index"][..., 0].flatten().tolist() == list(range(W * S))
    ref = render_videos(preset("simb-split"), seed, split, 0, W * S, T + 1)
    got = generator_frames(r, W, S)
    for key in FRAME_KEYS:
        assert_same_bytes(got[key], ref[key], key)


def test_make_parallel_env_static_reseed_and_offset():
    from envs import make_parallel_env

    W, S, T = 2, 2, 3
    env = make_parallel_env("simb", num_workers=W, scenes_per_worker=S, seed=0, serial=True, scene_offset=5, max_steps=T)
    try:
        env.set_seed(9, static_seed=True)  # one dataset seed for every worker
        r = env.rollout(T, PassivePolicy(env), break_when_any_done=False)
    finally:
        env.close()
    ref = render_videos(preset("simb"), 9, "train", 5, 5 + W * S, T + 1)
    assert_same_bytes(generator_frames(r, W, S)["pixels"], ref["pixels"], "pixels")


@pytest.mark.slow  # ~18 s here: two worker processes start (torch and Warp imports), step and stop
def test_make_parallel_env_processes_equal_generator_bytes():
    from envs import make_parallel_env

    W, S, T, seed = 2, 3, 4, 5
    env = make_parallel_env("simb", num_workers=W, scenes_per_worker=S, seed=seed, max_steps=T)
    try:
        r = env.rollout(T, PassivePolicy(env), break_when_any_done=False)
    finally:
        env.close()
    ref = render_videos(preset("simb"), seed, "train", 0, W * S, T + 1)
    got = generator_frames(r, W, S)
    for key in FRAME_KEYS:
        assert_same_bytes(got[key], ref[key], key)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_workers=0), r"^num_workers=0: must be an integer >= 1"),
        (dict(scenes_per_worker=1.5), r"^scenes_per_worker=1.5: must be an integer >= 1"),
        (dict(num_scenes=4), r"^num_scenes=4: set by scenes_per_worker here"),
        (dict(serial="yes"), r"^serial='yes': must be True or False"),
        (dict(seed=-1), r"^seed=-1: must be an integer in \[0, 2\*\*32\)"),
        (dict(preset="nope"), r"^preset='nope': unknown"),
    ],
)
def test_make_parallel_env_bad_arguments(kwargs, match):
    from envs import EnvError, make_parallel_env

    with pytest.raises(EnvError, match=match):
        make_parallel_env(**{"num_workers": 2, "scenes_per_worker": 2, "serial": True, **kwargs})


# --------------------------------------------------------------------------------------------------
# Transforms on pixels
def test_image_transforms_on_pixels():
    B, T, H, W = 2, 5, 32, 48

    def make():
        base = BilliardsEnv("simb-split", num_scenes=B, seed=2, max_steps=T)  # 96 x 192 frames
        return TransformedEnv(base, Compose(ToTensorImage(in_keys=["pixels"]), Resize(H, W, in_keys=["pixels"]),
                                            CatFrames(N=4, dim=-3, in_keys=["pixels"])))

    check_env_specs(make(), seed=0)
    env = make()
    r = env.rollout(T, PassivePolicy(env), break_when_any_done=False)
    assert r["pixels"].shape == (B, T, 12, H, W) and r["pixels"].dtype == torch.float32
    assert r["next", "pixels"].shape == (B, T, 12, H, W)
    # The newest frame of the stack is the env's frame, as float CHW in [0, 1], resized.
    raw = BilliardsEnv("simb-split", num_scenes=B, seed=2, max_steps=T)
    frames = raw.rollout(T, PassivePolicy(raw), break_when_any_done=False)["next", "pixels"]  # [B, T, 96, 192, 3]
    expect = Resize(H, W, in_keys=["x"])._apply_transform(frames.permute(0, 1, 4, 2, 3).float().div(255).flatten(0, 1))
    assert torch.allclose(r["next", "pixels"][:, :, -3:].flatten(0, 1), expect)
    # At the reset the stack is the first frame four times; a step later the previous frame moves back one slot.
    first = r["pixels"][:, 0]
    assert all(torch.equal(first[:, 3 * k : 3 * k + 3], first[:, 9:12]) for k in range(3))
    assert torch.equal(r["next", "pixels"][:, 1, 6:9], r["next", "pixels"][:, 0, 9:12])


# --------------------------------------------------------------------------------------------------
# No private TorchRL / tensordict API; the rollout fast path agrees with TorchRL's
PRIVATE_NAMES = ("_make_compatible_policy", "_new_unsafe", "_policy_is_tensordict_compatible", "_make_ordinal_device")


@pytest.mark.parametrize("module", sorted(p.name for p in ENVS_DIR.glob("*.py")))
def test_envs_use_no_private_torchrl_or_tensordict_api(module):
    source = (ENVS_DIR / module).read_text()
    assert not [name for name in PRIVATE_NAMES if name in source]


def test_rollout_options_are_the_ones_the_fast_path_knows():
    # Fails loudly when a TorchRL upgrade adds or changes a rollout option: the shared-frame path must then be re-checked.
    params = inspect.signature(EnvBase.rollout).parameters
    known = {"self", "max_steps", "policy", "callback", "break_when_any_done", "break_when_all_done", "trust_policy",
             *BilliardsEnv._SHARED_ROLLOUT_DEFAULTS}
    assert set(params) == known
    for name, default in BilliardsEnv._SHARED_ROLLOUT_DEFAULTS.items():
        assert params[name].default == default, name
    assert params["trust_policy"].default is False


def _push(velocity):
    return -0.25 * velocity  # [B, N, 2], within the action bounds


@pytest.mark.parametrize(
    "make_policy, trust",
    [
        (lambda env: TensorDictModule(_push, in_keys=["velocity"], out_keys=["impulse"]), False),
        (lambda env: (lambda td: td.set("impulse", _push(td["velocity"]))), True),
        (lambda env: (lambda tensordict: tensordict.set("impulse", _push(tensordict["velocity"]))), False),  # TorchRL's path
    ],
    ids=["module", "callable-trusted", "callable-generic"],
)
def test_rollout_with_other_policies_equals_torchrl_generic_rollout(make_policy, trust):
    fast_env = BilliardsEnv("simb-border", num_scenes=3, max_steps=6, seed=1)
    slow_env = BilliardsEnv("simb-border", num_scenes=3, max_steps=6, seed=1)
    policy = make_policy(fast_env)
    fast = fast_env.rollout(6, policy, trust_policy=trust)
    slow = slow_env.rollout(6, policy, trust_policy=trust, return_contiguous=True)
    assert set(fast.keys(True, True)) == set(slow.keys(True, True))
    for key in slow.keys(True, True):
        assert torch.equal(fast[key], slow[key]), key
    assert fast["impulse"].abs().sum() > 0


# --------------------------------------------------------------------------------------------------
# Names and docs
def test_frame_key_tuples_have_distinct_names():
    assert not hasattr(envs, "FRAME_KEYS")
    assert set(envs.WINDOW_FRAME_KEYS) <= set(envs.ENV_FRAME_KEYS)
    assert "pixels_float" in envs.ENV_FRAME_KEYS and "pixels_float" not in envs.WINDOW_FRAME_KEYS


@pytest.mark.parametrize("module", [billiards_env, window_sources], ids=lambda m: m.__name__)
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0, result


@pytest.mark.parametrize("name", ["BilliardsEnv", "PassivePolicy", "make_parallel_env", "DatasetWindows", "EnvWindows", "make_window_buffer"])
def test_public_api_has_args_and_example(name):
    doc = inspect.getdoc(getattr(envs, name))
    assert "Args:" in doc and ">>> " in doc
