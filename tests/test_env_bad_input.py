"""BilliardsEnv under hostile input: impulses, reset masks, rollout lengths and devices get one-line
EnvErrors that name the field, the bad value and what is allowed, and a refused call leaves the env's state as it was."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from envs import BilliardsEnv, PassivePolicy
from envs.env_errors import EnvError
from kernels import SimbError

B, N = 3, 3  # scenes, balls ("simb" has 3 balls)


def env_state(env: BilliardsEnv) -> dict[str, torch.Tensor]:
    """Everything a refused call must leave alone: the simulator's state and the env's counters."""
    return {
        "position": env.sim.state_position.clone(),
        "velocity": env.sim.state_velocity.clone(),
        "episode": env._episode.clone(),
        "step_count": env._step_count.clone(),
    }


def assert_state(env: BilliardsEnv, before: dict[str, torch.Tensor]) -> None:
    for key, value in env_state(env).items():
        assert torch.equal(value, before[key]), key


def stepped_env(**kwargs) -> tuple[BilliardsEnv, TensorDict]:
    env = BilliardsEnv("simb", num_scenes=B, seed=3, max_steps=50, **kwargs)
    policy = PassivePolicy(env)
    td = env.reset()
    for _ in range(2):
        td = env.step_mdp(env.step(policy(td)))
    return env, td


def test_error_is_a_simb_value_error():
    assert issubclass(EnvError, SimbError) and issubclass(EnvError, ValueError)


# --------------------------------------------------------------------------------------------------
# Item 6: impulses must be finite and bounded by the action spec
@pytest.mark.parametrize(
    "value, shown",
    [(float("nan"), "nan"), (float("inf"), "inf"), (float("-inf"), "-inf"), (1e6, "1000000.0"), (6.0001, "6.000")],
)
def test_non_finite_or_huge_impulse_is_refused_and_nothing_moves(value, shown):
    env, td = stepped_env()
    before = env_state(env)
    impulse = torch.zeros(B, N, 2)
    impulse[1, 2, 0] = value
    td.set("impulse", impulse)
    with pytest.raises(EnvError, match=rf"^impulse\[1, 2, 0\]={shown}[0-9]*: impulses must be finite and within \[-6, 6\] px/frame \(max_impulse=6"):
        env.step(td)
    assert_state(env, before)


def test_impulses_up_to_the_bound_are_taken_and_the_spec_says_the_bound():
    env, td = stepped_env(max_impulse=2.5)
    spec = env.action_spec["impulse"]
    assert isinstance(spec, Bounded)
    assert torch.equal(spec.space.low, torch.full((B, N, 2), -2.5)) and torch.equal(spec.space.high, torch.full((B, N, 2), 2.5))
    v0 = td["velocity"].clone()
    td.set("impulse", torch.full((B, N, 2), -2.5))
    env.step(td)  # exactly at the bound: accepted
    assert not torch.equal(env.sim.state_velocity.float(), v0)
    with pytest.raises(EnvError, match=r"within \[-2.5, 2.5\] px/frame \(max_impulse=2.5"):
        env.step(td.set("impulse", torch.full((B, N, 2), 3.0)))
    # Random actions come from the spec, so they stay inside the bound, and the specs stay consistent.
    random = env.rollout(5, break_when_any_done=False)
    assert random["impulse"].abs().max() <= 2.5 and random["impulse"].abs().sum() > 0
    check_env_specs(env, seed=1)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), "6", True, None])
def test_bad_max_impulse(bad):
    with pytest.raises(EnvError, match="^" + re.escape(f"max_impulse={bad!r}: must be a positive finite number (px/frame)")):
        BilliardsEnv("simb", num_scenes=2, max_impulse=bad)


def test_a_huge_impulse_is_refused_and_the_largest_allowed_keeps_balls_on_the_table():
    # An impulse of 1e6 would put a ball at x = 200040: it is refused; the largest allowed one keeps the ball on the table.
    env, td = stepped_env()
    with pytest.raises(EnvError):
        env.step(td.set("impulse", torch.full((B, N, 2), 1e6)))
    out = env.step(td.set("impulse", torch.full((B, N, 2), 6.0)))["next"]
    assert (out["position"].abs() < 200).all()


# --------------------------------------------------------------------------------------------------
# Item 11: bad reset masks are refused before any state changes
@pytest.mark.parametrize(
    "mask, shown",
    [
        (torch.ones(B, 1, 1, dtype=torch.bool), r"bool tensor of shape \(3, 1, 1\)"),
        (torch.tensor([1.0, 0.0, 1.0]), r"float32 tensor of shape \(3,\)"),
        (torch.tensor([1, 0, 1]), r"int64 tensor of shape \(3,\)"),
        (torch.tensor([[1], [0], [1]], dtype=torch.int32), r"int32 tensor of shape \(3, 1\)"),
        (torch.ones(B, 2, dtype=torch.bool), r"bool tensor of shape \(3, 2\)"),
    ],
    ids=["B11", "float", "int", "int32-B1", "B2"],
)
def test_bad_reset_mask_is_refused_before_touching_state(mask, shown):
    env, td = stepped_env()
    twin, td_twin = stepped_env()  # never offered the bad mask
    before = env_state(env)
    td.set("_reset", mask)
    with pytest.raises(EnvError, match=rf"^_reset={shown} on cpu: must be a bool tensor of shape \(3,\) or \(3, 1\)"):
        env.reset(td)
    assert_state(env, before)
    # The env goes on exactly as its twin: nothing was half-reset.
    policy = PassivePolicy(env)
    del td["_reset"]
    a, b = env.step(policy(td))["next"], twin.step(policy(td_twin))["next"]
    for key in ("pixels", "boxes", "position", "velocity", "step_count", "episode"):
        assert torch.equal(a[key], b[key]), key


def test_bad_reset_mask_is_refused_on_the_first_reset_too():
    env = BilliardsEnv("simb", num_scenes=B)
    with pytest.raises(EnvError, match=r"^_reset=float32 tensor of shape \(3,\)"):
        env.reset(TensorDict({"_reset": torch.ones(B)}, batch_size=[B]))
    assert not env._initialised and torch.equal(env._episode, torch.full((B,), -1))


def test_good_masks_still_reset_only_their_scenes():
    for mask in (torch.tensor([True, False, True]), torch.tensor([[False], [True], [False]])):
        env, td = stepped_env()
        out = env.reset(td.set("_reset", mask))
        assert torch.equal(out["episode"], mask.reshape(-1).long())


# --------------------------------------------------------------------------------------------------
# Item 13: rollout(0) and other lengths below 1
@pytest.mark.parametrize("steps", [0, -2, 2.5, "3"])
def test_rollout_length_below_one_is_a_clear_error(steps):
    env = BilliardsEnv("simb", num_scenes=2)
    with pytest.raises(EnvError, match=rf"^max_steps={steps!r}: a rollout takes an integer >= 1 steps"):
        env.rollout(steps, PassivePolicy(env))


# --------------------------------------------------------------------------------------------------
# Item 15: devices. The simulator stays where it was built; to() another device refuses instead of moving the specs only.
@pytest.fixture
def fake_cuda(monkeypatch):
    """As if one CUDA device were there (none is on this machine): refusals must come from the env, before any spec moves."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)


def test_to_own_device_is_a_no_op():
    env = BilliardsEnv("simb", num_scenes=2)
    assert env.to("cpu") is env and env.to(torch.device("cpu")) is env
    assert env.device == torch.device("cpu") and env.action_spec.device == torch.device("cpu")


def test_to_cuda_without_cuda_is_a_one_line_error():
    env = BilliardsEnv("simb", num_scenes=2)
    with pytest.raises(EnvError, match=r"^device='cuda': CUDA is not available on this machine; use device='cpu'$"):
        env.to("cuda")
    assert env.device == torch.device("cpu") and env.action_spec.device == torch.device("cpu")


@pytest.mark.parametrize("call, device", [(lambda e: e.cuda(), "cuda"), (lambda e: e.cuda(0), "cuda:0"),
                                          (lambda e: e.cuda(torch.device("cuda")), "cuda")])
def test_cuda_is_refused_as_to_cuda_is(call, device):
    """env.cuda() used to return the env unchanged, still on the CPU, while env.to("cuda") was refused."""
    env = BilliardsEnv("simb", num_scenes=2)
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal on a CUDA-less machine is not reachable")
    with pytest.raises(EnvError, match=rf"^device='{device}': CUDA is not available on this machine; use device='cpu'$"):
        call(env)
    assert env.device == torch.device("cpu") and env.cpu() is env


def test_cuda_on_a_cpu_env_refuses_like_to(fake_cuda):
    env = BilliardsEnv("simb", num_scenes=2)
    with pytest.raises(EnvError, match=r"^device='cuda': a BilliardsEnv stays on the device it was built on \(cpu\)"):
        env.cuda()
    assert env.sim.state_position.device == torch.device("cpu")


def test_to_another_device_refuses_and_leaves_simulator_and_specs(fake_cuda):
    env = BilliardsEnv("simb", num_scenes=2)
    td = env.reset()
    with pytest.raises(EnvError, match=r"^device='cuda': a BilliardsEnv stays on the device it was built on \(cpu\); build it there with BilliardsEnv\(\.\.\., device='cuda:0'\)"):
        env.to("cuda")
    assert env.device == torch.device("cpu")
    for spec in (env.observation_spec, env.action_spec, env.full_done_spec, env.full_reward_spec):
        assert spec.device == torch.device("cpu")
    assert env.sim.state_position.device == torch.device("cpu")
    env.step(PassivePolicy(env)(td))  # still usable


def test_collector_with_another_env_device_refuses(fake_cuda):
    from torchrl.collectors import Collector

    env = BilliardsEnv("simb", num_scenes=2, max_steps=3)
    with pytest.raises(EnvError, match=r"^device='cuda(:0)?': a BilliardsEnv stays on the device it was built on"):
        Collector(env, PassivePolicy(env), frames_per_batch=6, total_frames=6, env_device="cuda",
                  auto_register_policy_transforms=False)


@pytest.mark.filterwarnings("ignore:A policy device was provided but no parameter:UserWarning")  # PassivePolicy has none
def test_collector_with_the_env_device_and_a_policy_device():
    from torchrl.collectors import Collector

    env = BilliardsEnv("simb", num_scenes=2, max_steps=3)
    collector = Collector(env, PassivePolicy(env), frames_per_batch=6, total_frames=6, env_device="cpu", policy_device="cpu",
                          auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size == (2, 3)


@pytest.mark.parametrize(
    "device, match",
    [
        ("cuda", r"^device='cuda': CUDA is not available on this machine; use device='cpu'$"),
        ("mps", r"^device='mps': the Warp simulator runs on 'cpu' or 'cuda\[:k\]' only$"),
        ("gpu", r"^device='gpu': not a device; use 'cpu' or 'cuda\[:k\]'$"),
        (3.5, r"^device=3.5: not a device"),
    ],
)
def test_bad_device_at_construction(device, match):
    with pytest.raises(EnvError, match=match):
        BilliardsEnv("simb", num_scenes=2, device=device)


def test_unplaceable_scene_config_is_an_env_error():
    env = BilliardsEnv("simb", num_scenes=2, scene_config={"num_balls": 40, "radius": 3.0, "init_max_tries": 5})
    with pytest.raises(EnvError, match=r"^num_balls=40: could not place 40 balls of radius 3 in scene \d+ after 5 tries"):
        env.reset()
