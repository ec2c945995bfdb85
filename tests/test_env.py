"""BilliardsEnv and the window sources: specs, shapes, partial resets, seeding against the generator, collectors, replay slices, errors."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs import (
    BilliardsEnv,
    DatasetWindows,
    EnvWindows,
    PassivePolicy,
    add_rollout,
    make_window_buffer,
    sample_windows,
)
from envs.env_errors import EnvError
from kernels import BilliardSim, SceneConfig, preset, split_stream
from envs.datasets.write import generate_dataset
from kernels.videos import render_videos

PRESET_NAMES = ["simb", "simb-border", "simb-split"]
FRAME_KEYS = ("pixels", "boxes", "position", "velocity", "ball_mask")


def bits(x: torch.Tensor) -> torch.Tensor:
    """The raw bytes of a tensor, so that equality is byte for byte (-0.0 != 0.0, NaN == NaN)."""
    return x.contiguous().view(torch.uint8)


def assert_same_bytes(a: torch.Tensor, b: torch.Tensor, what: str = "") -> None:
    assert a.shape == b.shape and a.dtype == b.dtype, (what, a.shape, b.shape, a.dtype, b.dtype)
    assert torch.equal(bits(a), bits(b)), what


def frames_of(rollout, key: str) -> torch.Tensor:
    """Frames 0..T of a rollout of T steps without resets: the reset frame, then every step's new frame."""
    return torch.cat([rollout[key], rollout["next", key][:, -1:]], 1)


def passive_rollout(env: BilliardsEnv, steps: int, **kwargs):
    return env.rollout(steps, policy=PassivePolicy(env), break_when_any_done=False, **kwargs)


def sim_reference(name, start, stop, frames, seed, split="train", episode=0):
    """Frames of scenes start..stop-1 at `episode`, made by BilliardSim directly (the generator's recipe)."""
    B = stop - start
    sim = BilliardSim(preset(name), B, frames=frames, outputs=("pixels", "ball_mask"))
    sim.reset(seed, split_stream(split), scene_index=torch.arange(start, stop), episode=episode)
    fb = sim.run()
    return {"pixels": fb.pixels, "boxes": fb.boxes, "position": fb.position, "velocity": fb.velocity,
            "ball_mask": fb.ball_mask, "env_mask": sim.env_mask.clone()}


# --------------------------------------------------------------------------------------------------
# Specs and shapes
@pytest.mark.parametrize("name", PRESET_NAMES)
@pytest.mark.parametrize(
    "options",
    [dict(), dict(pixels_float=True), dict(pixels=False, masks=False), dict(pixels=False, pixels_float=True, masks=False)],
    ids=["default", "with-float", "state-only", "float-only"],
)
def test_check_env_specs(name, options):
    env = BilliardsEnv(name, num_scenes=3, max_steps=4, **options)
    check_env_specs(env, seed=7)
    obs = set(env.observation_spec.keys())
    assert {"boxes", "position", "velocity", "step_count", "scene_index", "episode"} <= obs
    assert ("pixels" in obs) == options.get("pixels", True)
    assert ("pixels_float" in obs) == options.get("pixels_float", False)
    assert ("ball_mask" in obs) == ("env_mask" in obs) == options.get("masks", True)
    td = env.reset()
    assert set(td.keys()) == obs | {"done", "terminated", "truncated"}


def test_rollout_shapes_and_auto_reset_over_several_episodes():
    B, T, max_steps = 4, 11, 4
    env = BilliardsEnv("simb-split", num_scenes=B, max_steps=max_steps, pixels_float=True)
    cfg = env.scene_config
    H, W, N = cfg.height, cfg.width, cfg.num_balls
    r = passive_rollout(env, T)
    assert r.batch_size == (B, T)
    expect = {"pixels": ((H, W, 3), torch.uint8), "pixels_float": ((3, H, W), torch.float32), "boxes": ((N, 4), torch.float32),
              "position": ((N, 2), torch.float32), "velocity": ((N, 2), torch.float32), "ball_mask": ((H, W), torch.uint8),
              "env_mask": ((H, W), torch.uint8), "step_count": ((1,), torch.int64), "episode": ((), torch.int64)}
    for key, (shape, dtype) in expect.items():
        for k in (key, ("next", key)):
            assert r[k].shape == (B, T, *shape) and r[k].dtype == dtype, k
    assert r["impulse"].shape == (B, T, N, 2)
    for k in ("reward", "done", "terminated", "truncated"):
        assert r["next", k].shape == (B, T, 1)
    steps = torch.arange(T) % max_steps
    assert torch.equal(r["step_count"][..., 0], steps.expand(B, T))
    assert torch.equal(r["episode"], (torch.arange(T) // max_steps).expand(B, T))
    assert torch.equal(r["next", "done"][..., 0], (steps == max_steps - 1).expand(B, T))
    assert torch.equal(r["next", "truncated"], r["next", "done"]) and not r["next", "terminated"].any()
    assert not r["next", "reward"].any()
    # The float frames are the 8-bit frames over 255, channels first.
    assert torch.equal(r["pixels_float"], r["pixels"].permute(0, 1, 4, 2, 3).float() / 255)


@pytest.mark.parametrize("options", [dict(), dict(pixels_float=True), dict(masks=False)], ids=["default", "float", "no-masks"])
@pytest.mark.parametrize("steps", [3, 6])
@pytest.mark.parametrize("random_policy", [False, True])
def test_shared_frame_rollout_equals_torchrl_generic_rollout(options, steps, random_policy):
    fast_env = BilliardsEnv("simb-border", num_scenes=3, max_steps=6, seed=4, **options)
    slow_env = BilliardsEnv("simb-border", num_scenes=3, max_steps=6, seed=4, **options)
    policy = None if random_policy else PassivePolicy(fast_env)
    torch.manual_seed(0)
    fast = fast_env.rollout(steps, policy)  # TorchRL's default break_when_any_done=True: same run, no done before the end
    torch.manual_seed(0)
    slow = slow_env.rollout(steps, policy, return_contiguous=True)  # TorchRL's generic loop and stack
    assert fast.batch_size == slow.batch_size == (3, steps) and fast.names == slow.names == [None, "time"]
    assert set(fast.keys(True, True)) == set(slow.keys(True, True))
    for key in slow.keys(True, True):
        assert_same_bytes(fast[key], slow[key], str(key))
    # Root frame t+1 and next frame t are one piece of memory in the shared-frame rollout, separate in the generic one.
    assert fast["pixels"][:, 1:].data_ptr() == fast["next", "pixels"][:, :-1].data_ptr()
    assert slow["pixels"][:, 1:].data_ptr() != slow["next", "pixels"][:, :-1].data_ptr()
    # Both envs end in the same state: the next rollout (new episodes) agrees too.
    assert (fast_env.rollout(2, PassivePolicy(fast_env)) == slow_env.rollout(2, PassivePolicy(slow_env), return_contiguous=True)).all()


def test_returned_observations_are_never_overwritten():
    env = BilliardsEnv("simb", num_scenes=3, max_steps=50, pixels_float=True)
    policy = PassivePolicy(env)
    td0 = env.reset()
    frame0 = td0.clone()
    td0 = env.step(policy(td0))  # td0 now also holds the action and ("next", frame 1)
    frame1 = td0["next"].clone()
    cur = env.step_mdp(td0)
    for _ in range(5):
        cur = env.step_mdp(env.step(policy(cur)))
    assert not torch.equal(cur["boxes"], frame1["boxes"])  # the simulator has moved on ...
    env.reset(cur.set("_reset", torch.tensor([True, False, True])))
    env.reset()
    # ... yet what earlier steps returned is unchanged (the env hands out copies of its frame buffer).
    assert (td0.exclude("impulse", "next") == frame0).all()
    assert (td0["next"] == frame1).all()


# --------------------------------------------------------------------------------------------------
# Seeding: the env's first episode is the generator's video, byte for byte
@pytest.mark.parametrize("name", PRESET_NAMES)
def test_first_episode_equals_generator_videos_byte_for_byte(name):
    seed, offset, B, T = 123, 5, 4, 25
    env = BilliardsEnv(name, num_scenes=B, seed=seed, split="test", scene_offset=offset, max_steps=T - 1)
    r = passive_rollout(env, T - 1)
    ref = render_videos(preset(name), seed, "test", offset, offset + B, T)
    sim = sim_reference(name, offset, offset + B, T, seed, "test")
    for key in FRAME_KEYS:
        assert_same_bytes(frames_of(r, key), ref[key], key)
        assert_same_bytes(frames_of(r, key), sim[key], key)
    assert_same_bytes(r["env_mask"][:, 0], ref["env_mask"], "env_mask")
    assert torch.equal(r["scene_index"][:, 0], torch.arange(offset, offset + B))


def test_later_episodes_are_simulator_episodes():
    seed, B, steps = 9, 3, 6
    env = BilliardsEnv("simb-border", num_scenes=B, seed=seed, max_steps=steps)
    r = passive_rollout(env, 3 * steps)  # episodes 0, 1, 2
    for e in range(3):
        ref = sim_reference("simb-border", 0, B, steps, seed, episode=e)
        window = slice(e * steps, (e + 1) * steps)
        for key in FRAME_KEYS:
            assert_same_bytes(r[key][:, window], ref[key], f"{key} episode {e}")
        assert_same_bytes(r["env_mask"][:, window], ref["env_mask"][:, None].expand(B, steps, *ref["env_mask"].shape[1:]), "env_mask")
        # The episode's final frame is in ("next", ...) of its last step only.
        last = sim_reference("simb-border", 0, B, steps + 1, seed, episode=e)
        assert_same_bytes(r["next", "boxes"][:, window.stop - 1], last["boxes"][:, -1], "final frame")


def test_set_seed_restarts_episodes_of_the_new_seed():
    env = BilliardsEnv("simb", num_scenes=4, seed=1, max_steps=5)
    passive_rollout(env, 3)
    passive_rollout(env, 3)
    env.set_seed(77)
    a = passive_rollout(env, 4)
    b = passive_rollout(BilliardsEnv("simb", num_scenes=4, seed=77, max_steps=5), 4)
    assert (a == b).all()
    assert torch.equal(a["episode"], torch.zeros(4, 4, dtype=torch.int64))
    c = passive_rollout(BilliardsEnv("simb", num_scenes=4, seed=78, max_steps=5), 4)
    assert not torch.equal(a["position"], c["position"])


def test_splits_differ_and_scene_offset_shifts_scenes():
    a = BilliardsEnv("simb", num_scenes=6, split="train").reset()
    b = BilliardsEnv("simb", num_scenes=6, split="test").reset()
    c = BilliardsEnv("simb", num_scenes=3, split="train", scene_offset=3).reset()
    assert not torch.isin(a["position"].flatten(), b["position"].flatten()).any()
    assert torch.equal(a["position"][3:], c["position"]) and torch.equal(a["pixels"][3:], c["pixels"])


# --------------------------------------------------------------------------------------------------
# Partial resets
@pytest.mark.parametrize("mask_shape", ["[B]", "[B,1]"])
def test_partial_reset_touches_only_masked_scenes(mask_shape):
    B, seed = 6, 4
    env = BilliardsEnv("simb-split", num_scenes=B, seed=seed, max_steps=100)
    twin = BilliardsEnv("simb-split", num_scenes=B, seed=seed, max_steps=100)  # never partially reset
    policy = PassivePolicy(env)
    td, td_twin = env.reset(), twin.reset()
    for _ in range(3):
        td = env.step_mdp(env.step(policy(td)))
        td_twin = twin.step_mdp(twin.step(policy(td_twin)))
    before = td.clone()
    mask = torch.tensor([True, False, False, True, False, False])
    td.set("_reset", mask if mask_shape == "[B]" else mask[:, None])
    after = env.reset(td)
    keep, new = ~mask, mask
    # Unmasked scenes: state, frame, step count and episode untouched.
    for key in ("pixels", "boxes", "position", "velocity", "ball_mask", "env_mask", "step_count", "episode"):
        assert_same_bytes(after[key][keep], before[key][keep], key)
    assert torch.equal(env.sim.state_position[keep], twin.sim.state_position[keep])
    # Masked scenes: frame 0 of their episode 1.
    ref = sim_reference("simb-split", 0, B, 2, seed, episode=1)
    for key in ("pixels", "boxes", "position", "velocity", "ball_mask"):
        assert_same_bytes(after[key][new], ref[key][new, 0], key)
    assert_same_bytes(after["env_mask"][new], ref["env_mask"][new], "env_mask")
    assert torch.equal(after["step_count"][new], torch.zeros(2, 1, dtype=torch.int64))
    assert torch.equal(after["episode"], mask.long())
    # The next step continues the unmasked trajectories exactly, and starts the masked ones' episode 1.
    nxt = env.step(policy(after))["next"]
    nxt_twin = twin.step(policy(td_twin))["next"]
    for key in ("pixels", "boxes", "position", "velocity", "ball_mask"):
        assert_same_bytes(nxt[key][keep], nxt_twin[key][keep], key)
        assert_same_bytes(nxt[key][new], ref[key][new, 1], key)
    assert torch.equal(nxt["step_count"][..., 0], torch.tensor([1, 4, 4, 1, 4, 4]))


def test_first_reset_is_full_whatever_the_mask():
    # No scene has a state yet, so all are drawn; TorchRL still pads the unmasked entries of the returned tensordict
    # (the input held no observation for them), hence the check on the next step, which every scene takes.
    env, fresh = BilliardsEnv("simb", num_scenes=3), BilliardsEnv("simb", num_scenes=3)
    td = env.reset(TensorDict({"_reset": torch.tensor([True, False, False])}, batch_size=[3]))
    assert torch.equal(td["episode"], torch.zeros(3, dtype=torch.int64))
    policy = PassivePolicy(env)
    assert (env.step(policy(td))["next"] == fresh.step(policy(fresh.reset()))["next"]).all()


# --------------------------------------------------------------------------------------------------
# Actions, rewards and random policies
def test_impulse_changes_velocity_and_random_policy_is_not_passive():
    env = BilliardsEnv("simb", num_scenes=4, max_steps=10, masks=False, pixels=False)
    td = env.reset()
    v0 = td["velocity"].clone()
    td["impulse"] = torch.full((4, 3, 2), 0.25)
    nxt = env.step(td)["next"]
    assert not torch.equal(nxt["velocity"], v0)
    random = env.rollout(3, break_when_any_done=False)  # policy=None: TorchRL draws N(0, 1) impulses
    assert random["impulse"].abs().sum() > 0
    passive = passive_rollout(env, 3)
    assert torch.equal(passive["impulse"], torch.zeros_like(passive["impulse"]))


def test_reward_fn_sees_the_step():
    def reward_fn(td):
        return td["position"][..., 0].mean(-1, keepdim=True) + td["impulse"].sum((-1, -2))[:, None]

    env = BilliardsEnv("simb", num_scenes=3, max_steps=10, reward_fn=reward_fn)
    r = passive_rollout(env, 4)
    assert torch.allclose(r["next", "reward"], r["next", "position"][..., 0].mean(-1, keepdim=True))
    assert "impulse" not in r["next"].keys()


# --------------------------------------------------------------------------------------------------
# Collectors
def test_single_collector_gives_generator_videos():
    from torchrl.collectors import Collector

    B, T = 4, 6
    env = BilliardsEnv("simb", num_scenes=B, seed=2, max_steps=T)
    collector = Collector(env, PassivePolicy(env), frames_per_batch=B * T, total_frames=2 * B * T,
                          auto_register_policy_transforms=False)
    batches = [b.clone() for b in collector]
    collector.shutdown()
    assert [b.batch_size for b in batches] == [torch.Size([B, T])] * 2
    ref = render_videos(preset("simb"), 2, "train", 0, B, T)
    assert_same_bytes(batches[0]["pixels"], ref["pixels"])
    assert torch.equal(batches[1]["episode"], torch.ones(B, T, dtype=torch.int64))


@pytest.mark.filterwarnings("ignore:SharedMemWeightSyncScheme was created without:FutureWarning")  # the policy has no weights
def test_multisync_collector_two_workers_disjoint_scenes():
    from torchrl.collectors import MultiSyncCollector

    B, T, seed = 4, 5, 3
    makers = [functools.partial(BilliardsEnv, "simb", num_scenes=B, seed=seed, max_steps=T, scene_offset=w * B) for w in range(2)]
    collector = MultiSyncCollector(makers, policy=PassivePolicy(BilliardsEnv("simb", num_scenes=B)),
                                   frames_per_batch=2 * B * T, total_frames=2 * B * T)
    try:
        batch = next(iter(collector)).clone()
    finally:
        collector.shutdown()
    batch = batch.reshape(-1, T)  # [workers * B, T]
    first = batch[:, 0]
    assert torch.equal(first["step_count"][:, 0], torch.zeros(2 * B, dtype=torch.int64))
    assert sorted(first["scene_index"].tolist()) == list(range(2 * B))
    # No scene twice: every initial configuration differs from every other one.
    pos = first["position"].flatten(1)  # [2B, N*2]
    same = (pos[:, None] == pos[None]).all(-1)
    assert torch.equal(same, torch.eye(2 * B, dtype=torch.bool))
    order = torch.argsort(first["scene_index"])
    ref = render_videos(preset("simb"), seed, "train", 0, 2 * B, T)
    assert_same_bytes(batch["pixels"][order], ref["pixels"])


# --------------------------------------------------------------------------------------------------
# Windows: dataset, live env, replay buffer
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "simb-split"
    generate_dataset(root, preset("simb-split"), "simb-split", "train", videos=5, frames=30, seed=11, progress=False)
    return root


def test_dataset_windows_index_and_batch(dataset):
    ds = DatasetWindows(dataset, t_ref=4, t_pred=20)
    assert len(ds) == 5 * 7 and ds.locate(9) == (1, 2) and ds.meta["seed"] == 11
    w = ds[9]
    assert w.batch_size == (24,) and w["pixels"].shape == (24, 96, 192, 3) and w["boxes"].shape == (24, 3, 4)
    assert_same_bytes(w["pixels"], ds.data["pixels"][1, 2:26])
    idx = [34, 0, 9, 9, 17]
    batch = ds.get_batch(idx)
    assert batch.batch_size == (5, 24)
    for j, i in enumerate(idx):
        assert (batch[j] == ds[i]).all()
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False, collate_fn=lambda b: b)
    assert (next(iter(loader)) == ds.get_batch([0, 1, 2, 3])).all()


def test_dataset_window_equals_env_rollout_with_same_seed(dataset):
    ds = DatasetWindows(dataset, t_ref=4, t_pred=20, keys=FRAME_KEYS)
    env = BilliardsEnv("simb-split", num_scenes=5, seed=11, max_steps=29)
    r = passive_rollout(env, 29)
    for video, start in [(0, 0), (3, 6), (4, 2)]:
        window = ds[video * ds.starts_per_video + start]
        for key in FRAME_KEYS:
            assert_same_bytes(window[key], frames_of(r, key)[video, start : start + 24], key)
    from_env = next(iter(EnvWindows("simb-split", batch_size=5, seed=11, num_batches=1)))
    assert (from_env == ds.get_batch([v * ds.starts_per_video for v in range(5)]).select(*from_env.keys())).all()


def test_env_windows_deterministic_fresh_and_offset_starts():
    make = functools.partial(EnvWindows, "simb", batch_size=3, t_ref=2, t_pred=3, seed=5, num_batches=2)
    a, b = list(make()), list(make())
    assert all((x == y).all() for x, y in zip(a, b))
    assert a[0].batch_size == (3, 5) and set(a[0].keys()) == {"pixels", "boxes"}
    assert not torch.equal(a[0]["boxes"], a[1]["boxes"])  # batch 1 = episode 1: other scenes
    ref = sim_reference("simb", 0, 3, 5, 5, episode=1)
    assert_same_bytes(a[1]["pixels"], ref["pixels"])
    resumed = list(make(start_batch=1))
    assert len(resumed) == 1 and (resumed[0] == a[1]).all()
    shifted = make(max_start=6)
    starts = shifted._starts(0)
    w = next(iter(shifted))
    ref = sim_reference("simb", 0, 3, 11, 5, episode=0)
    for s in range(3):
        assert_same_bytes(w["boxes"][s], ref["boxes"][s, int(starts[s]) : int(starts[s]) + 5])


def test_replay_slices_never_cross_episode_ends(tmp_path):
    torch.manual_seed(0)
    B, max_steps = 3, 7
    rb = make_window_buffer(2000, t_ref=2, t_pred=3, scratch_dir=tmp_path / "rb")
    env = BilliardsEnv("simb", num_scenes=B, max_steps=max_steps, masks=False)
    add_rollout(rb, env, 17)  # episodes of 7, 7 and 3 steps (the last one too short for a window)
    add_rollout(rb, env, 12)  # new episodes; the rollout's end is marked done
    windows = sample_windows(rb, 400)
    assert windows.batch_size == (400, 5) and windows["pixels"].shape == (400, 5, 64, 64, 3)
    for key in ("scene_index", "episode"):
        assert (windows[key] == windows[key][:, :1]).all(), key
    steps = windows["step_count"][..., 0]
    assert (steps[:, 1:] - steps[:, :-1] == 1).all()
    assert (steps[:, -1] <= max_steps - 1).all()
    # Frames are those of the scene's episode: check a few against the simulator.
    for w in windows[:5]:
        b, e, t0 = int(w["scene_index"][0]), int(w["episode"][0]), int(w["step_count"][0])
        ref = sim_reference("simb", b, b + 1, t0 + 5, 0, episode=e)
        assert_same_bytes(w["boxes"], ref["boxes"][0, t0:])
    # Rollout 1: episodes 0, 1 (7 steps) and 2 (3 steps, too short); rollout 2: episodes 3 (7 steps) and 4 (5 steps).
    assert set(windows["episode"][:, 0].tolist()) == {0, 1, 3, 4}


# --------------------------------------------------------------------------------------------------
# Clear errors
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(preset="simb-nope"), r"preset='simb-nope': unknown; choose one of simb, simb-border, simb-split"),
        (dict(num_scenes=0), r"num_scenes=0: must be an integer >= 1"),
        (dict(num_scenes=2.5), r"num_scenes=2.5: must be an integer >= 1"),
        (dict(split="dev"), r"split='dev': unknown; choose one of train, test, val"),
        (dict(seed=-1), r"seed=-1: must be an integer in \[0, 2\*\*32\)"),
        (dict(max_steps=0), r"max_steps=0: must be an integer >= 1"),
        (dict(scene_offset=-3), r"scene_offset=-3: must be an integer >= 0"),
        (dict(scene_config={"num_balls": 3, "colour": 1}), r"scene_config=\{'num_balls': 3, 'colour': 1\}: unknown fields \['colour'\]"),
        (dict(scene_config={"radius": 40.0}), r"radius=40.0: too large for the table"),
        (dict(pixels="yes"), r"pixels='yes': must be True or False"),
        (dict(reward_fn=3), r"reward_fn=3: must be a callable"),
    ],
)
def test_bad_env_arguments(kwargs, match):
    with pytest.raises(EnvError, match="^" + match):
        BilliardsEnv(**{"num_scenes": 2, **kwargs})


@pytest.mark.parametrize(
    "impulse, match",
    [
        (torch.zeros(2, 3), r"impulse=float32 tensor of shape \(2, 3\) on cpu: must have shape \(2, 3, 2\)"),
        (torch.zeros(2, 4, 2), r"impulse=float32 tensor of shape \(2, 4, 2\) on cpu: must have shape \(2, 3, 2\)"),
        (torch.zeros(2, 3, 2, dtype=torch.float64), r"impulse=float64 tensor of shape \(2, 3, 2\) on cpu: must be float32"),
        (torch.zeros(2, 3, 2, dtype=torch.int64), r"impulse=int64 tensor of shape \(2, 3, 2\) on cpu: must be float32"),
    ],
)
def test_bad_actions(impulse, match):
    env = BilliardsEnv("simb", num_scenes=2)
    td = env.reset()
    td.set("impulse", impulse)
    with pytest.raises(EnvError, match="^" + match):
        env.step(td)


def test_missing_action_and_bad_reward_and_bad_reset_mask():
    env = BilliardsEnv("simb", num_scenes=2)
    with pytest.raises(EnvError, match=r"^impulse=None: step\(\) needs a float32 impulse \(2, 3, 2\)"):
        env.step(env.reset())
    env = BilliardsEnv("simb", num_scenes=2, reward_fn=lambda td: torch.zeros(3))
    with pytest.raises(EnvError, match=r"^reward=float32 tensor of shape \(3,\) on cpu: reward_fn must return one reward per scene, \[2, 1\]"):
        env.rollout(1, PassivePolicy(env))
    env = BilliardsEnv("simb", num_scenes=2)
    env.reset()
    with pytest.raises(EnvError, match=r"^_reset=bool tensor of shape \(2, 2\) on cpu: must be a bool tensor of shape \(2,\) or \(2, 1\)"):
        env.reset(TensorDict({"_reset": torch.ones(2, 2, dtype=torch.bool)}, batch_size=[2]))


def test_bad_window_arguments(dataset, tmp_path):
    with pytest.raises(EnvError, match=r"^t_ref=0: must be an integer >= 1"):
        DatasetWindows(dataset, t_ref=0)
    with pytest.raises(EnvError, match=r"^t_ref=True: must be an integer >= 1"):
        DatasetWindows(dataset, t_ref=True)
    with pytest.raises(EnvError, match=r"^t_ref=20, t_pred=20: t_ref \+ t_pred = 40 is longer than the dataset's 30 frames per video"):
        DatasetWindows(dataset, t_ref=20, t_pred=20)
    with pytest.raises(EnvError, match=r"^keys=\['pixels', 'depth'\]: choose a non-empty subset"):
        DatasetWindows(dataset, keys=("pixels", "depth"))
    with pytest.raises(EnvError, match=r"^root='.*': not a tensordict memmap dataset"):
        DatasetWindows(tmp_path)
    ds = DatasetWindows(dataset)
    with pytest.raises(EnvError, match=r"^index=35: out of range for 35 windows \(allowed -35..34\)"):
        ds[35]
    with pytest.raises(EnvError, match=r"^indices=\[0 .. 99\] \(min .. max\): out of range for 35 windows"):
        ds.get_batch([0, 99])
    with pytest.raises(EnvError, match=r"^max_size=10: must be an integer >= t_ref \+ t_pred = 24"):
        make_window_buffer(10)
    with pytest.raises(EnvError, match=r"^max_start=-1: must be an integer >= 0"):
        EnvWindows("simb", batch_size=2, max_start=-1)
    with pytest.raises(EnvError, match=r"^batch_size=0: must be an integer >= 1"):
        EnvWindows("simb", batch_size=0)


def test_scene_config_overrides_and_replaces_the_preset():
    env = BilliardsEnv("simb", num_scenes=2, scene_config={"num_balls": 4, "height": 48})
    assert env.observation_spec["boxes"].shape == (2, 4, 4) and env.observation_spec["pixels"].shape == (2, 48, 64, 3)
    check_env_specs(env, seed=None)
    cfg = SceneConfig(height=40, width=50, num_balls=2)
    env = BilliardsEnv("simb", num_scenes=2, scene_config=cfg)
    assert env.scene_config is cfg and env.reset()["pixels"].shape == (2, 40, 50, 3)


def test_the_repr_says_how_the_env_was_built():
    env = BilliardsEnv("simb-border", num_scenes=3, seed=2, split="test", max_steps=5, masks=False)
    text = repr(env)
    for part in ("BilliardsEnv(preset='simb-border'", "num_scenes=3", "device=cpu", "seed=2", "split='test'",
                 "max_steps=5", "masks=False"):
        assert part in text, (part, text)
    assert "\n" not in text
