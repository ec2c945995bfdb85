"""BilliardsEnv: a batched TorchRL environment over one BilliardSim, all scenes stepped by one kernel launch per phase."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from kernels import BilliardSim, SceneConfig, split_stream
from kernels import preset as preset_config

from .env_errors import EnvError, as_env_errors, is_int, need

ACTION_KEY = "impulse"
DEFAULT_MAX_IMPULSE = 6.0
"""Default bound on each impulse component, px/frame: the presets' top speed, so one step can strike a resting ball
to any speed the generator draws."""
IMAGE_KEYS = ("pixels", "pixels_float", "ball_mask")
"""Per-frame image observations, each optional."""
ENV_FRAME_KEYS = ("pixels", "pixels_float", "ball_mask", "boxes", "position", "velocity")
"""Every observation of BilliardsEnv that changes from frame to frame (the others are per episode or bookkeeping);
the shared-frame rollout writes these once into one buffer per key."""


def _describe(value) -> str:
    """A short form of a bad input for an error message (tensors by dtype and shape, not by their values)."""
    if isinstance(value, torch.Tensor):
        return f"{str(value.dtype).removeprefix('torch.')} tensor of shape {tuple(value.shape)} on {value.device}"
    return repr(value)


def check_device(device) -> torch.device:
    """`device` as a torch.device the Warp simulator can run on; EnvError otherwise (before torch or Warp complain)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise EnvError(f"device={device!r}: not a device; use 'cpu' or 'cuda[:k]'") from None
    need(dev.type in ("cpu", "cuda"), f"device={str(device)!r}: the Warp simulator runs on 'cpu' or 'cuda[:k]' only")
    if dev.type == "cuda":
        need(torch.cuda.is_available(), f"device={str(device)!r}: CUDA is not available on this machine; use device='cpu'")
        count = torch.cuda.device_count()
        if dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        need(dev.index < count, f"device={str(device)!r}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    return dev


def resolve_scene_config(preset: str, scene_config: SceneConfig | Mapping | None) -> SceneConfig:
    """The preset's SceneConfig; a mapping in scene_config replaces some of its fields, a SceneConfig replaces it all.

    Args:
        preset: "simb", "simb-border" or "simb-split".
        scene_config: None (the preset as it is), a mapping of SceneConfig fields to replace, or a whole SceneConfig.

    Example:
        >>> resolve_scene_config("simb", {"num_balls": 4}).num_balls
        4
    """
    with as_env_errors():  # the kernels layer names the preset (or field) and what is allowed
        base = preset_config(preset)
        if isinstance(scene_config, SceneConfig):
            return scene_config
        if scene_config is None:
            return base
        need(isinstance(scene_config, Mapping), f"scene_config={scene_config!r}: must be a SceneConfig, a mapping of SceneConfig fields, or None")
        known = {f.name for f in dataclasses.fields(SceneConfig)}
        unknown = sorted(set(scene_config) - known)
        need(not unknown, f"scene_config={dict(scene_config)!r}: unknown fields {unknown}; SceneConfig has {', '.join(sorted(known))}")
        return base.replace(**dict(scene_config))


class BilliardsEnv(EnvBase):
    """`num_scenes` SimB billiard scenes as one TorchRL env with batch_size [num_scenes], on one BilliardSim.

    Every step launches the step kernel and the render kernel once for all scenes; there is no per-scene Python.

    Args:
        preset: scene family, "simb", "simb-border" or "simb-split" (defaults to "simb-split").
        num_scenes: scenes B stepped together; the env's batch_size is [B] (defaults to 1024).
        seed: dataset seed in [0, 2**32), as `simb generate --seed` (defaults to 0).
        split: "train", "test" or "val"; each split draws its own scenes (defaults to "train").
        device: "cpu" or "cuda[:k]": where the simulator, the specs and every returned tensor live. The env stays
            there: `env.to(device)` is a no-op for that device and raises EnvError for any other (see Devices).
        max_steps: steps per episode before truncation (defaults to 100).
        scene_offset: slot b holds scene `scene_offset + b` (defaults to 0); disjoint offsets give disjoint scenes.
        pixels: expose `pixels` uint8 [B, H, W, 3] (defaults to True).
        pixels_float: expose `pixels_float` float32 [B, 3, H, W] in [0, 1] (defaults to False).
        masks: expose `ball_mask` and `env_mask` (defaults to True).
        reward_fn: `reward_fn(next_td) -> [B, 1]`, or None for zero rewards (defaults to None).
        scene_config: None, a mapping of SceneConfig fields to replace in the preset, or a whole SceneConfig.
        max_impulse: bound on each impulse component, px/frame (defaults to 6, the presets' top speed). The action
            spec is Bounded(-max_impulse, max_impulse), and `step` refuses non-finite or larger impulses.

    Example:
        >>> from envs import BilliardsEnv, PassivePolicy
        >>> env = BilliardsEnv("simb", num_scenes=4, seed=0, max_steps=10)
        >>> rollout = env.rollout(10, policy=PassivePolicy(env), break_when_any_done=False)
        >>> rollout.batch_size
        torch.Size([4, 10])
        >>> rollout["pixels"].shape, rollout["next", "boxes"].shape
        (torch.Size([4, 10, 64, 64, 3]), torch.Size([4, 10, 3, 4]))

    Scenes and seeding: slot b in its e-th episode (e = 0, 1, ... counted per slot, +1 at each reset of that slot)
    is scene `scene_offset + b` at episode e of (scene config, `seed`, `split`). Episode 0 is therefore byte for byte
    video `scene_offset + b` of `simb generate --preset P --split S --seed s` (positions, velocities, boxes, pixels,
    masks). `set_seed(s)` switches the dataset seed and restarts every slot's episode count, so the next reset
    gives episode 0 of seed s again; `set_next_episode(e)` makes the next reset start every slot at episode e.
    Several workers (ParallelEnv, SerialEnv, multi-process collectors): give each its own `scene_offset`, as
    `make_parallel_env` does, and seed them with `set_seed(s, static_seed=True)` (TorchRL's default derives a new
    seed per worker, i.e. another dataset per worker).

    Time: `reset()` returns frame 0 of the episode (nothing is stepped); each `step()` adds the `impulse` action
    [B, N, 2] (px/frame) to the ball velocities, advances one frame and renders it, returning frame t+1. A passive
    rollout of T-1 steps plus the reset observation is exactly frames 0..T-1 of the generator. Episodes are
    truncated after `max_steps` steps (per-slot `step_count`); billiards never terminate, so `terminated` is
    always False and `done == truncated`.

    Actions: `impulse` float32 [B, N, 2] on the env's device, each component finite and within
    [-max_impulse, max_impulse]; anything else raises EnvError naming the entry and its value (one host sync a
    step for the check). The physics tests collisions once a substep, so it stays faithful while a ball moves less
    than two radii a substep (speeds below 2 r / dt = 20 px/frame for the presets); repeated impulses can add up
    past that, which is the agent's business.

    Partial resets: a `"_reset"` entry (bool, [B] or [B, 1]) resets only the marked slots, without host syncs;
    before the first reset (and after `set_seed`) every slot is reset whatever the mask, as none has a state. Any
    other mask (another shape, a float or integer dtype) raises EnvError before any state is touched.

    Observations: `boxes` [B, N, 4], `position`, `velocity` [B, N, 2] (float32, px and px/frame, the state at the
    start of the frame), `step_count` [B, 1], `scene_index`, `episode` [B] (int64, which scene this is), and, by
    option, `pixels` uint8 [B, H, W, 3], `pixels_float` float32 [B, 3, H, W] in [0, 1] (quantised like `pixels`),
    `ball_mask` uint8 [B, H, W] (0 = no ball, k = ball k-1) and `env_mask` uint8 [B, H, W] (0 free, 1 border, 2 bar).
    Returned tensors are never written again by the env (frames are copied out of the simulator's reused frame
    buffer, or into a rollout's buffer slot written once), so tensordicts from earlier steps stay valid.
    TorchRL transforms work on `pixels` as on any image env, e.g.
    `TransformedEnv(env, Compose(ToTensorImage(), Resize(32, 32), CatFrames(4, dim=-3)))`.

    Rollouts: `env.rollout(T)` with 1 <= T <= max_steps (no reset inside; other arguments at their defaults apart
    from policy, break_when_any_done/all_done and trust_policy; policy None, a TensorDictModuleBase such as
    PassivePolicy, or any policy with trust_policy=True) writes each frame once, straight into one [B, T+1]
    buffer per frame key, and returns `rollout[key] = buffer[:, :T]`, `rollout["next", key] = buffer[:, 1:]`:
    the same values as TorchRL's generic rollout, without its stack of two more copies of every frame. The two
    entries are overlapping views (an in-place edit of one shows in the other; `.clone()` to separate them), and
    `env_mask` is one tensor shared by both. Longer rollouts, other policies (TorchRL wraps those),
    `return_contiguous=True` and every other option take TorchRL's generic path (separate, contiguous tensors).
    `rollout(T)` with T < 1 raises EnvError.

    Reward: zeros [B, 1] unless `reward_fn(next_td) -> [B, 1]` is given; it sees the step's new observations
    and the `impulse` that led to them.

    Random actions: `env.rollout(T)` with no policy (and TorchRL collectors with policy=None) draws the action
    from the action spec, i.e. impulses uniform in [-max_impulse, max_impulse] on every ball at every step -- NOT
    the passive SimB dynamics. Agents-free (passive) rollouts are `env.rollout(T, policy=PassivePolicy(env))`.

    Devices: build the env where it should run (`device=`); `to()` does not move the simulator, so TorchRL
    collectors must get `env_device=None` (they then use the env's device) or the env's own device, and a
    different `env_device` raises EnvError at the collector's construction. `policy_device` is free: the
    collector moves each observation to the policy's device and the action back to the env's device, where
    `step` checks it (an impulse on another device raises EnvError). `storing_device` chooses where collected
    batches are kept.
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
        max_impulse: float = DEFAULT_MAX_IMPULSE,
    ) -> None:
        need(is_int(num_scenes) and num_scenes >= 1, f"num_scenes={num_scenes!r}: must be an integer >= 1")
        need(is_int(max_steps) and max_steps >= 1, f"max_steps={max_steps!r}: must be an integer >= 1")
        need(is_int(scene_offset) and scene_offset >= 0, f"scene_offset={scene_offset!r}: must be an integer >= 0")
        self._check_seed(seed)
        with as_env_errors():
            stream = split_stream(split)  # names the split and the known ones
        need(reward_fn is None or callable(reward_fn), f"reward_fn={reward_fn!r}: must be a callable td -> [B, 1] or None")
        for name, flag in (("pixels", pixels), ("pixels_float", pixels_float), ("masks", masks)):
            need(isinstance(flag, bool), f"{name}={flag!r}: must be True or False")
        need(
            isinstance(max_impulse, (int, float)) and not isinstance(max_impulse, bool) and 0 < max_impulse < float("inf"),
            f"max_impulse={max_impulse!r}: must be a positive finite number (px/frame)",
        )
        config = resolve_scene_config(preset, scene_config)
        device = check_device(device)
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
        self.max_impulse = float(max_impulse)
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
        # While a shared-frame rollout runs: its [B, T+1, ...] buffer per frame key, and the next frame's slot.
        self._frame_sink: dict[str, torch.Tensor] | None = None
        self._sink_frames = 0
        self._sink_slot = 0
        self._action_shape = torch.Size([B, config.num_balls, 2])
        self._make_specs()

    # ----------------------------------------------------------------------------------------------
    @staticmethod
    def _check_seed(seed) -> None:
        need(is_int(seed) and 0 <= seed < 2**32, f"seed={seed!r}: must be an integer in [0, 2**32)")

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
        m = self.max_impulse
        self.action_spec = Composite(
            {ACTION_KEY: Bounded(-m, m, shape=(B, N, 2), dtype=torch.float32, device=dev)}, shape=(B,), device=dev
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
        """The frame just rendered, as tensors nobody writes again (the simulator reuses its buffer at the next render)."""
        fb = self._frame
        frame = {
            "boxes": fb.boxes[:, 0],  # [B, N, 4]
            "position": fb.position[:, 0],  # [B, N, 2]
            "velocity": fb.velocity[:, 0],  # [B, N, 2]
        }
        if fb.pixels is not None:
            frame["pixels"] = fb.pixels[:, 0]  # [B, H, W, 3]
        if fb.pixels_float is not None:
            frame["pixels_float"] = fb.pixels_float[:, 0]  # [B, 3, H, W]
        if fb.ball_mask is not None:
            frame["ball_mask"] = fb.ball_mask[:, 0]  # [B, H, W]
        if self._frame_sink is None:
            obs = {k: v.clone() for k, v in frame.items()}
        else:
            obs = {k: self._to_sink(k, v) for k, v in frame.items()}
            self._sink_slot += 1
        obs.update(step_count=self._step_count, scene_index=self._scene_index, episode=self._episode)  # [B, 1], [B], [B]
        if fb.ball_mask is not None:
            obs["env_mask"] = self._env_mask  # [B, H, W]
        return obs

    def _to_sink(self, key: str, frame: torch.Tensor) -> torch.Tensor:
        """Copy a frame into its slot of the rollout's buffer [B, T+1, ...]; the slot is written only this once."""
        buf = self._frame_sink.get(key)
        if buf is None:
            B = self.num_scenes
            buf = self._frame_sink[key] = torch.empty((B, self._sink_frames, *frame.shape[1:]), dtype=frame.dtype, device=frame.device)
        slot = buf[:, self._sink_slot]
        slot.copy_(frame)
        return slot

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B, dev = self.num_scenes, self.device
        reset = self._checked_reset_mask(tensordict)  # before any state changes
        if self._frame_sink is not None and self._sink_slot != 0:
            raise RuntimeError("BilliardsEnv: reset during a shared-frame rollout (its frames would be misplaced)")
        if reset is None or not self._initialised:
            mask = None
            self._episode = self._episode + 1
            self._step_count = torch.zeros(B, 1, dtype=torch.int64, device=dev)
        else:
            mask = reset.reshape(B).to(device=dev)  # [B] bool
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
        return TensorDict(obs, batch_size=self.batch_size, device=dev)

    def _checked_reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor | None:
        """The `_reset` entry, or None; EnvError unless it is a bool tensor [B] or [B, 1] (no host sync)."""
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            return None
        B = self.num_scenes
        need(
            isinstance(reset, torch.Tensor) and reset.dtype == torch.bool and tuple(reset.shape) in ((B,), (B, 1)),
            f"_reset={_describe(reset)}: must be a bool tensor of shape ({B},) or ({B}, 1), True for each scene to reset",
        )
        return reset

    def _check_placed(self) -> None:
        """One host sync per full reset: a custom config may be too crowded to place every scene."""
        failed = self.sim.failed_scenes()
        if len(failed):
            cfg = self.scene_config
            raise EnvError(
                f"num_balls={cfg.num_balls}: could not place {cfg.num_balls} balls of radius {cfg.radius:g} in scene "
                f"{self.scene_offset + int(failed[0])} after {cfg.init_max_tries} tries; use fewer or smaller balls"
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
        out = TensorDict(obs, batch_size=self.batch_size, device=self.device)
        if self.reward_fn is None:
            reward = torch.zeros(self.num_scenes, 1, dtype=torch.float32, device=self.device)  # [B, 1]
        else:
            out.set(ACTION_KEY, impulse)
            reward = self._checked_reward(self.reward_fn(out))
            del out[ACTION_KEY]
        out.set("reward", reward)
        return out

    def _check_action(self, impulse) -> None:
        shape = tuple(self._action_shape)
        need(impulse is not None, f"{ACTION_KEY}=None: step() needs a float32 impulse {shape} in the tensordict (zeros = passive)")
        need(
            isinstance(impulse, torch.Tensor) and impulse.shape == self._action_shape,
            f"{ACTION_KEY}={_describe(impulse)}: must have shape {shape} (scenes, balls, xy)",
        )
        need(impulse.dtype == torch.float32, f"{ACTION_KEY}={_describe(impulse)}: must be float32 (px/frame)")
        need(impulse.device == self.device, f"{ACTION_KEY}={_describe(impulse)}: must be on the env's device {self.device}")
        m = self.max_impulse
        # One reduction and one host sync: NaN fails the comparison as inf and too-large values do.
        if not bool(impulse.abs().amax() <= m):
            bad = (~(impulse.abs() <= m)).nonzero()[0].tolist()
            value = impulse[tuple(bad)].item()
            raise EnvError(
                f"{ACTION_KEY}[{', '.join(map(str, bad))}]={value!r}: impulses must be finite and within "
                f"[-{m:g}, {m:g}] px/frame (max_impulse={m:g}, the action spec's bounds)"
            )

    def _checked_reward(self, reward) -> torch.Tensor:
        B = self.num_scenes
        need(
            isinstance(reward, torch.Tensor) and reward.numel() == B,
            f"reward={_describe(reward)}: reward_fn must return one reward per scene, [{B}, 1]",
        )
        return reward.reshape(B, 1).to(device=self.device, dtype=torch.float32)

    # ----------------------------------------------------------------------------------------------
    _SHARED_ROLLOUT_DEFAULTS = {
        "auto_reset": True,
        "auto_cast_to_device": False,
        "return_contiguous": False,
        "tensordict": None,
        "set_truncated": False,
        "out": None,
        "storing_device": None,
        "set_state": False,
        "actions": None,
    }
    """rollout() options the shared-frame path supports only at these values (others: break_when_*, trust_policy)."""

    def rollout(self, max_steps: int, policy=None, callback=None, **kwargs) -> TensorDictBase:
        """TorchRL's rollout; up to max_steps steps from a fresh reset, frames are written once (see the class doc).

        Args:
            max_steps: steps to take, an integer >= 1 (EnvError otherwise).
            policy: None (random impulses from the action spec), PassivePolicy(env) (agents-free), or any TorchRL policy.
            callback: as in TorchRL's rollout; given, the generic path is taken.
            **kwargs: TorchRL's rollout options (break_when_any_done, return_contiguous, ...).
        """
        need(is_int(max_steps) and max_steps >= 1, f"max_steps={max_steps!r}: a rollout takes an integer >= 1 steps")
        free = {"break_when_any_done", "break_when_all_done", "trust_policy"}
        trust_policy = bool(kwargs.get("trust_policy", False))
        shared = (
            callback is None
            and max_steps <= self.max_steps
            # Policies TorchRL's rollout uses as they are (anything else it wraps): public API only, no private wrapper.
            and (policy is None or trust_policy or isinstance(policy, TensorDictModuleBase))
            and all(k in free or (k in self._SHARED_ROLLOUT_DEFAULTS and v is self._SHARED_ROLLOUT_DEFAULTS[k])
                    for k, v in kwargs.items())
            and not (kwargs.get("break_when_any_done") and kwargs.get("break_when_all_done"))
        )
        if not shared:
            return super().rollout(max_steps, policy, callback, **kwargs)
        return self._rollout_shared_frames(max_steps, self.rand_action if policy is None else policy)

    def _rollout_shared_frames(self, steps: int, policy) -> TensorDictBase:
        """No reset can happen before the last step (it truncates at the earliest), so frame t+1 of step t is the root
        frame of step t+1 and both can live in one buffer; TorchRL's loop and stack handle every other entry."""
        sink: dict[str, torch.Tensor] = {}
        shared_keys = [*ENV_FRAME_KEYS, "env_mask"]
        skip = [*shared_keys, *(("next", k) for k in shared_keys)]
        kept = []
        self._frame_sink, self._sink_frames, self._sink_slot = sink, steps + 1, 0
        try:
            td = self.reset()
            env_mask = td.get("env_mask", None)  # [B, H, W], the same for every step (no reset inside)
            for i in range(steps):
                td.update(policy(td))
                if i == steps - 1:
                    step_td = self.step(td)
                else:
                    step_td, td = self.step_and_maybe_reset(td)
                kept.append(step_td.exclude(*skip))
        finally:
            self._frame_sink = None
        out = torch.stack(kept, 1)  # [B, steps]: actions, done flags, rewards, counters
        for key, buf in sink.items():  # buf [B, steps + 1, ...]
            out.set(key, buf[:, :steps])
            out.set(("next", key), buf[:, 1:])
        if env_mask is not None:
            mask = env_mask[:, None].expand(self.num_scenes, steps, *env_mask.shape[1:]).clone()  # [B, steps, H, W]
            out.set("env_mask", mask)
            out.set(("next", "env_mask"), mask)
        out.refine_names(..., "time")
        return out

    def set_next_episode(self, episode: int) -> None:
        """Make the next reset a full one that starts every slot at `episode` (e.g. to resume a stream of episodes)."""
        need(is_int(episode) and episode >= 0, f"episode={episode!r}: must be an integer >= 0")
        self._episode = torch.full_like(self._episode, episode - 1)
        self._initialised = False

    def cuda(self, device=None) -> BilliardsEnv:
        """As `to("cuda")` (or `to("cuda:i")`): refused like it, unless the env is already there."""
        if isinstance(device, int) and not isinstance(device, bool):
            device = f"cuda:{device}"
        return self.to("cuda" if device is None else device)

    def cpu(self) -> BilliardsEnv:
        """As `to("cpu")`."""
        return self.to("cpu")

    def __repr__(self) -> str:
        # EnvBase's repr lists the specs; what tells two envs apart is how they were built.
        size = f"{self.scene_config.height}x{self.scene_config.width}"
        return (f"{type(self).__name__}(preset={self.preset!r}, num_scenes={self.num_scenes}, device={self.device}, "
                f"seed={self.seed}, split={self.split!r}, scene_offset={self.scene_offset}, max_steps={self.max_steps}, "
                f"image={size}, balls={self.scene_config.num_balls}, pixels={self.with_pixels}, "
                f"pixels_float={self.with_pixels_float}, masks={self.with_masks}, max_impulse={self.max_impulse:g})")

    def to(self, device) -> BilliardsEnv:
        """No-op for the env's own device; EnvError for any other (the simulator stays where it was built).

        TorchRL's collectors call this with their `env_device`: leave that None, or give the env's device.
        """
        target = check_device(device)  # a one-line error for unknown devices or a CUDA-less machine
        if target == self.device:
            return self
        raise EnvError(
            f"device={str(device)!r}: a BilliardsEnv stays on the device it was built on ({self.device}); build it "
            f"there with BilliardsEnv(..., device={str(target)!r}), and give collectors env_device=None"
        )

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
    `policy=None`, TorchRL's rollout and collectors draw random actions from the action spec, i.e. impulses
    uniform in [-max_impulse, max_impulse] on every ball at every step.

    Holds only the action's shape, dtype and device (not the env), so it pickles cheaply to collector workers.

    Args:
        env: the env (BilliardsEnv, or a batched or transformed env over it) whose `impulse` spec gives the shape,
            dtype and device of the zeros.

    Example:
        >>> from envs import BilliardsEnv, PassivePolicy
        >>> env = BilliardsEnv("simb", num_scenes=2)
        >>> PassivePolicy(env)(env.reset())["impulse"].abs().sum()
        tensor(0.)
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


def make_parallel_env(
    preset: str = "simb-split",
    num_workers: int = 2,
    scenes_per_worker: int = 64,
    seed: int = 0,
    split: str = "train",
    serial: bool = False,
    scene_offset: int = 0,
    **env_kwargs,
) -> EnvBase:
    """A ParallelEnv (or SerialEnv) of BilliardsEnv workers holding disjoint, consecutive scene ranges.

    Worker w holds scenes `scene_offset + w * scenes_per_worker ... + scenes_per_worker - 1`, so the batched env's
    [num_workers, scenes_per_worker] batch, flattened, is scenes scene_offset, scene_offset + 1, ... in order, and
    its first episode equals `simb generate --preset P --seed s --split x` byte for byte. (Built with TorchRL's
    defaults, `ParallelEnv(n, BilliardsEnv)` gives every worker the same scenes.) Reseed with
    `env.set_seed(s, static_seed=True)`: TorchRL's default derives another seed, i.e. another dataset, per worker.

    Args:
        preset: scene family, "simb", "simb-border" or "simb-split".
        num_workers: worker envs (processes for ParallelEnv), an integer >= 1.
        scenes_per_worker: scenes each worker steps at once (its BilliardsEnv's num_scenes), an integer >= 1.
        seed: dataset seed, the same for every worker.
        split: "train", "test" or "val".
        serial: True for a SerialEnv (one process), False for a ParallelEnv.
        scene_offset: first scene of worker 0.
        **env_kwargs: other BilliardsEnv arguments, the same for every worker (they must pickle for ParallelEnv).

    Example:
        >>> from envs import PassivePolicy, make_parallel_env
        >>> env = make_parallel_env("simb", num_workers=2, scenes_per_worker=3, seed=0, serial=True, max_steps=5)
        >>> rollout = env.rollout(5, PassivePolicy(env), break_when_any_done=False)
        >>> rollout.batch_size, rollout["scene_index"][:, :, 0].flatten().tolist()
        (torch.Size([2, 3, 5]), [0, 1, 2, 3, 4, 5])
        >>> env.close()
    """
    from torchrl.envs import ParallelEnv, SerialEnv

    need(is_int(num_workers) and num_workers >= 1, f"num_workers={num_workers!r}: must be an integer >= 1")
    need(is_int(scenes_per_worker) and scenes_per_worker >= 1, f"scenes_per_worker={scenes_per_worker!r}: must be an integer >= 1")
    need(is_int(scene_offset) and scene_offset >= 0, f"scene_offset={scene_offset!r}: must be an integer >= 0")
    need(isinstance(serial, bool), f"serial={serial!r}: must be True or False")
    need("num_scenes" not in env_kwargs, f"num_scenes={env_kwargs.get('num_scenes')!r}: set by scenes_per_worker here, not as a BilliardsEnv argument")
    common = dict(preset=preset, num_scenes=scenes_per_worker, seed=seed, split=split, **env_kwargs)
    # Build one worker here first, so bad arguments raise EnvError now rather than inside a worker process.
    BilliardsEnv(**{**common, "num_scenes": 1, "scene_offset": scene_offset}).close()
    per_worker = [{**common, "scene_offset": scene_offset + w * scenes_per_worker} for w in range(num_workers)]
    batched = SerialEnv if serial else ParallelEnv
    return batched(num_workers, BilliardsEnv, create_env_kwargs=per_worker)


__all__ = ["BilliardsEnv", "PassivePolicy", "make_parallel_env", "resolve_scene_config", "check_device", "ACTION_KEY", "ENV_FRAME_KEYS"]
