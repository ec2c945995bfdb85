"""BilliardsEnv: a batched TorchRL environment over one BilliardSim, all scenes stepped by one kernel launch per phase."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from kernels import BilliardSim, ConfigError, SceneConfig, split_stream
from kernels import preset as preset_config

ACTION_KEY = "impulse"
IMAGE_KEYS = ("pixels", "pixels_float", "ball_mask")
"""Per-frame image observations, each optional."""


def _need(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def resolve_scene_config(preset: str, scene_config: SceneConfig | Mapping | None) -> SceneConfig:
    """The preset's SceneConfig; a mapping in scene_config replaces some of its fields, a SceneConfig replaces it all."""
    base = preset_config(preset)  # raises ConfigError (a ValueError) naming the preset and the known ones
    if isinstance(scene_config, SceneConfig):
        return scene_config
    if scene_config is None:
        return base
    _need(isinstance(scene_config, Mapping), f"scene_config={scene_config!r}: must be a SceneConfig, a mapping of SceneConfig fields, or None")
    known = {f.name for f in dataclasses.fields(SceneConfig)}
    unknown = sorted(set(scene_config) - known)
    _need(not unknown, f"scene_config fields {unknown}: unknown; SceneConfig has {', '.join(sorted(known))}")
    return base.replace(**dict(scene_config))


class BilliardsEnv(EnvBase):
    """`num_scenes` SimB billiard scenes as one TorchRL env with batch_size [num_scenes], on one BilliardSim.

    Every step launches the step kernel and the render kernel once for all scenes; there is no per-scene Python.

    Scenes and seeding: slot b in its e-th episode (e = 0, 1, ... counted per slot, +1 at each reset of that slot)
    is scene `scene_offset + b` at episode e of (scene config, `seed`, `split`). Episode 0 is therefore byte for byte
    video `scene_offset + b` of `simb generate --preset P --split S --seed s` (positions, velocities, boxes, pixels,
    masks). `set_seed(s)` switches the dataset seed and restarts every slot's episode count, so the next reset
    gives episode 0 of seed s again; `set_next_episode(e)` makes the next reset start every slot at episode e.

    Time: `reset()` returns frame 0 of the episode (nothing is stepped); each `step()` adds the `impulse` action
    [B, N, 2] (px/frame) to the ball velocities, advances one frame and renders it, returning frame t+1. A passive
    rollout of T-1 steps plus the reset observation is exactly frames 0..T-1 of the generator. Episodes are
    truncated after `max_steps` steps (per-slot `step_count`); billiards never terminate, so `terminated` is
    always False and `done == truncated`.

    Partial resets: a `"_reset"` entry ([B] or [B, 1] bool) resets only the marked slots, without host syncs;
    before the first reset (and after `set_seed`) every slot is reset whatever the mask, as none has a state.

    Observations: `boxes` [B, N, 4], `position`, `velocity` [B, N, 2] (float32, px and px/frame, the state at the
    start of the frame), `step_count` [B, 1], `scene_index`, `episode` [B] (int64, which scene this is), and, by
    option, `pixels` uint8 [B, H, W, 3], `pixels_float` float32 [B, 3, H, W] in [0, 1] (quantised like `pixels`),
    `ball_mask` uint8 [B, H, W] (0 = no ball, k = ball k-1) and `env_mask` uint8 [B, H, W] (0 free, 1 border, 2 bar).
    Returned tensors are never written again by the env (the per-step images are copies of the simulator's
    reused frame buffer), so tensordicts from earlier steps stay valid.

    Reward: zeros [B, 1] unless `reward_fn(next_td) -> [B, 1]` is given; it sees the step's new observations
    and the `impulse` that led to them.

    Random actions: `env.rollout(T)` with no policy (and TorchRL collectors with policy=None) draws the action
    from the action spec, i.e. impulses ~ N(0, 1) px/frame on every ball at every step -- NOT the passive
    SimB dynamics. Agents-free (passive) rollouts are `env.rollout(T, policy=PassivePolicy(env))`.
    """

    def __init__(
        self,
        preset: str = "simb-split",
        num_scenes: int = 1024,
        seed: int = 0,
        split: str = "train",
        device: str | torch.device = "cpu",
        max_steps: int = 100,
        scene_offset: int = 0,
        pixels: bool = True,
        pixels_float: bool = False,
        masks: bool = True,
        reward_fn: Callable[[TensorDictBase], torch.Tensor] | None = None,
        scene_config: SceneConfig | Mapping | None = None,
    ) -> None:
        _need(_is_int(num_scenes) and num_scenes >= 1, f"num_scenes={num_scenes!r}: must be an integer >= 1")
        _need(_is_int(max_steps) and max_steps >= 1, f"max_steps={max_steps!r}: must be an integer >= 1")
        _need(_is_int(scene_offset) and scene_offset >= 0, f"scene_offset={scene_offset!r}: must be an integer >= 0")
        self._check_seed(seed)
        stream = split_stream(split)  # raises ConfigError naming the split and the known ones
        _need(reward_fn is None or callable(reward_fn), f"reward_fn={reward_fn!r}: must be a callable td -> [B, 1] or None")
        for name, flag in (("pixels", pixels), ("pixels_float", pixels_float), ("masks", masks)):
            _need(isinstance(flag, bool), f"{name}={flag!r}: must be True or False")
        config = resolve_scene_config(preset, scene_config)
        device = torch.device(device)
        super().__init__(device=device, batch_size=torch.Size([num_scenes]))

        self.preset = preset
        self.scene_config = config
        self.num_scenes = B = num_scenes
        self.seed = seed
        self.split = split
        self.stream = stream
        self.max_steps = max_steps
        self.scene_offset = scene_offset
        self.reward_fn = reward_fn
        self.with_pixels, self.with_pixels_float, self.with_masks = pixels, pixels_float, masks
        # The simulator renders only the images asked for: a state-only env costs no pixel writes.
        outputs = tuple(k for k, on in zip(IMAGE_KEYS, (pixels, pixels_float, masks)) if on)
        # frames=1: the simulator renders every step into the same buffer, which _step copies out.
        self.sim = BilliardSim(config, B, device=device, frames=1, outputs=outputs)
        self._frame = self.sim.buffers

        dev = self.device
        self._scene_index = torch.arange(scene_offset, scene_offset + B, dtype=torch.int64, device=dev)  # [B]
        # The tensors below are replaced, never written in place, so earlier tensordicts that hold them stay valid.
        self._episode = torch.full((B,), -1, dtype=torch.int64, device=dev)  # [B], -1 = never reset
        self._step_count = torch.zeros(B, 1, dtype=torch.int64, device=dev)  # [B, 1]
        self._env_mask = None  # [B, H, W] uint8 snapshot of the current episodes' masks
        self._initialised = False
        self._action_shape = torch.Size([B, config.num_balls, 2])
        self._make_specs()

    # ----------------------------------------------------------------------------------------------
    @staticmethod
    def _check_seed(seed) -> None:
        _need(_is_int(seed) and 0 <= seed < 2**32, f"seed={seed!r}: must be an integer in [0, 2**32)")

    def _make_specs(self) -> None:
        cfg, B = self.scene_config, self.num_scenes
        H, W, N = cfg.height, cfg.width, cfg.num_balls
        dev = self.device
        obs = {
            "boxes": Unbounded(shape=(B, N, 4), dtype=torch.float32, device=dev),
            "position": Unbounded(shape=(B, N, 2), dtype=torch.float32, device=dev),
            "velocity": Unbounded(shape=(B, N, 2), dtype=torch.float32, device=dev),
            "step_count": Bounded(0, self.max_steps, shape=(B, 1), dtype=torch.int64, device=dev),
            "scene_index": Unbounded(shape=(B,), dtype=torch.int64, device=dev),
            "episode": Unbounded(shape=(B,), dtype=torch.int64, device=dev),
        }
        if self.with_pixels:
            obs["pixels"] = Bounded(0, 255, shape=(B, H, W, 3), dtype=torch.uint8, device=dev)
        if self.with_pixels_float:
            obs["pixels_float"] = Bounded(0.0, 1.0, shape=(B, 3, H, W), dtype=torch.float32, device=dev)
        if self.with_masks:
            obs["ball_mask"] = Bounded(0, N, shape=(B, H, W), dtype=torch.uint8, device=dev)
            obs["env_mask"] = Bounded(0, 2, shape=(B, H, W), dtype=torch.uint8, device=dev)
        self.observation_spec = Composite(obs, shape=(B,), device=dev)
        self.action_spec = Composite(
            {ACTION_KEY: Unbounded(shape=(B, N, 2), dtype=torch.float32, device=dev)}, shape=(B,), device=dev
        )
        self.reward_spec = Composite(
            {"reward": Unbounded(shape=(B, 1), dtype=torch.float32, device=dev)}, shape=(B,), device=dev
        )
        self.done_spec = Composite(
            {k: Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev) for k in ("done", "terminated", "truncated")},
            shape=(B,),
            device=dev,
        )

    # ----------------------------------------------------------------------------------------------
    def _observation(self) -> dict[str, torch.Tensor]:
        """The frame just rendered, as fresh tensors (the simulator reuses its buffer at the next render)."""
        fb = self._frame
        obs = {
            "boxes": fb.boxes[:, 0].clone(),  # [B, N, 4]
            "position": fb.position[:, 0].clone(),  # [B, N, 2]
            "velocity": fb.velocity[:, 0].clone(),  # [B, N, 2]
            "step_count": self._step_count,  # [B, 1]
            "scene_index": self._scene_index,  # [B]
            "episode": self._episode,  # [B]
        }
        if fb.pixels is not None:
            obs["pixels"] = fb.pixels[:, 0].clone()  # [B, H, W, 3]
        if fb.pixels_float is not None:
            obs["pixels_float"] = fb.pixels_float[:, 0].clone()  # [B, 3, H, W]
        if fb.ball_mask is not None:
            obs["ball_mask"] = fb.ball_mask[:, 0].clone()  # [B, H, W]
            obs["env_mask"] = self._env_mask  # [B, H, W]
        return obs

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B, dev = self.num_scenes, self.device
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None or not self._initialised:
            mask = None
            self._episode = self._episode + 1
            self._step_count = torch.zeros(B, 1, dtype=torch.int64, device=dev)
        else:
            _need(reset.numel() == B, f"_reset of shape {tuple(reset.shape)}: must hold one flag per scene ([{B}] or [{B}, 1])")
            mask = reset.reshape(B).to(device=dev, dtype=torch.bool)  # [B]
            self._episode = self._episode + mask
            self._step_count = self._step_count.masked_fill(mask[:, None], 0)
        self.sim.reset(self.seed, self.stream, self._scene_index, self._episode, mask=mask)
        if mask is None:
            self._check_placed()
        self._initialised = True
        if self.with_masks:
            # The simulator rewrites its env_mask in place at every reset: keep a snapshot per episode instead.
            self._env_mask = self.sim.env_mask.clone()
        self.sim.render(0)
        obs = self._observation()
        false = torch.zeros(B, 1, dtype=torch.bool, device=dev)  # [B, 1]
        obs.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict._new_unsafe(obs, batch_size=self.batch_size, device=dev)

    def _check_placed(self) -> None:
        """One host sync per full reset: a custom config may be too crowded to place every scene."""
        failed = self.sim.failed_scenes()
        if len(failed):
            cfg = self.scene_config
            raise ConfigError(
                f"scene {self.scene_offset + int(failed[0])}: could not place {cfg.num_balls} balls of radius "
                f"{cfg.radius:g} after {cfg.init_max_tries} tries; use fewer or smaller balls"
            )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        impulse = tensordict.get(ACTION_KEY, None)
        self._check_action(impulse)
        self.sim.step(impulse)
        self.sim.render(0)
        self._step_count = self._step_count + 1  # [B, 1]
        truncated = self._step_count >= self.max_steps  # [B, 1]
        obs = self._observation()
        obs.update(
            done=truncated,
            terminated=torch.zeros_like(truncated),
            truncated=truncated.clone(),
        )
        out = TensorDict._new_unsafe(obs, batch_size=self.batch_size, device=self.device)
        if self.reward_fn is None:
            reward = torch.zeros(self.num_scenes, 1, dtype=torch.float32, device=self.device)  # [B, 1]
        else:
            out.set(ACTION_KEY, impulse)
            reward = self._checked_reward(self.reward_fn(out))
            del out[ACTION_KEY]
        out.set("reward", reward)
        return out

    def _check_action(self, impulse) -> None:
        if impulse is None:
            raise KeyError(f"{ACTION_KEY!r}: missing from the tensordict passed to step(); write a [B, N, 2] float32 impulse (zeros = passive)")
        _need(
            isinstance(impulse, torch.Tensor) and impulse.shape == self._action_shape,
            f"{ACTION_KEY} of shape {tuple(getattr(impulse, 'shape', ()))}: must be {tuple(self._action_shape)} (scenes, balls, xy)",
        )
        _need(impulse.dtype == torch.float32, f"{ACTION_KEY} of dtype {impulse.dtype}: must be torch.float32 (px/frame)")
        _need(impulse.device == self.device, f"{ACTION_KEY} on device {impulse.device}: must be on the env's device {self.device}")

    def _checked_reward(self, reward) -> torch.Tensor:
        B = self.num_scenes
        _need(
            isinstance(reward, torch.Tensor) and reward.numel() == B,
            f"reward_fn returned shape {tuple(getattr(reward, 'shape', ()))}: must return one reward per scene, [{B}, 1]",
        )
        return reward.reshape(B, 1).to(device=self.device, dtype=torch.float32)

    def set_next_episode(self, episode: int) -> None:
        """Make the next reset a full one that starts every slot at `episode` (e.g. to resume a stream of episodes)."""
        _need(_is_int(episode) and episode >= 0, f"episode={episode!r}: must be an integer >= 0")
        self._episode = torch.full_like(self._episode, episode - 1)
        self._initialised = False

    def _set_seed(self, seed: int | None) -> None:
        """Switch the dataset seed; every slot starts again at episode 0 with its next (full) reset."""
        if seed is None:
            return
        self._check_seed(seed)
        self.seed = seed
        self._episode = torch.full_like(self._episode, -1)
        self._initialised = False


class PassivePolicy(TensorDictModuleBase):
    """Writes zero impulses: the agents-free policy, under which a BilliardsEnv follows the plain SimB dynamics.

    Agents-free rollouts are `env.rollout(T, policy=PassivePolicy(env))`. Do not drop the policy: with
    `policy=None`, TorchRL's rollout and collectors draw random actions from the action spec, i.e. N(0, 1)
    impulses on every ball at every step.

    Holds only the action's shape, dtype and device (not the env), so it pickles cheaply to collector workers.
    """

    def __init__(self, env: EnvBase) -> None:
        super().__init__()
        spec = env.full_action_spec[ACTION_KEY]
        self.in_keys = []
        self.out_keys = [ACTION_KEY]
        self.action_shape = tuple(spec.shape)
        self.action_dtype = spec.dtype
        self.action_device = spec.device

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # A fresh tensor each call: a stored tensordict's action must not change when a later one is edited.
        tensordict.set(ACTION_KEY, torch.zeros(self.action_shape, dtype=self.action_dtype, device=self.action_device))
        return tensordict


__all__ = ["BilliardsEnv", "PassivePolicy", "resolve_scene_config", "ACTION_KEY"]
