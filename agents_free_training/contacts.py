"""P1 split by what a ball does in steps 1..20: touches a wall or the bar, moves freely, or rests.

Whether a model uses the scene's context (SimB-Border's walls, SimB-Split's bar) shows only where a ball meets it. A
model blind to the context (a constant or fixed hourglass input never sees the frames) can match one that sees it
on P1 over all balls if contacts are few or cost little; this split says which.

A contact is read from the generator's velocities, not from pixels: the wall and bar rules (simb-physics.md) set
one velocity component to +|v| or -|v| and leave the other alone, so a frame whose velocity changes only in sign,
component by component, had one. A ball-pair exchange changes the components' sizes, so it is not one; a frame with
both a wall and a pair contact is not read as a wall contact either, so the contact share is a lower bound. At rest,
a ball's velocity is exactly zero.
"""

from __future__ import annotations

import torch
from torch import Tensor

BALL_CLASSES = ("contact", "free", "rest")
"""contact: one wall or bar contact or more in steps 1..20; free: moves, no such contact; rest: velocity zero
throughout (never struck, or struck after step 20)."""


def wall_contacts(velocity: Tensor) -> Tensor:
    """Velocities [..., L, N, 2] -> bool [..., L - 1, N]: the move from frame t to t + 1 had a wall or bar contact."""
    before, after = velocity[..., :-1, :, :], velocity[..., 1:, :, :]  # [..., L - 1, N, 2]
    sign_only = (before.abs() == after.abs()).all(-1)  # [..., L - 1, N]
    return sign_only & (before != after).any(-1)


def ball_classes(velocity: Tensor, t_ref: int, steps: int) -> Tensor:
    """Velocities of windows [W, L, N, 2] -> int64 [W, N]: 0 contact, 1 free, 2 rest, over predicted steps 1..steps.

    Step k's target is frame t_ref - 1 + k, so the moves that shape steps 1..steps are those from frame t_ref - 1 to
    frame t_ref - 1 + steps.
    """
    if velocity.dim() != 4 or velocity.shape[-1] != 2:
        raise ValueError(f"velocity shape {tuple(velocity.shape)}: must be [windows, frames, balls, 2]")
    if t_ref < 1 or steps < 1 or velocity.shape[1] < t_ref + steps:
        raise ValueError(f"t_ref={t_ref}, steps={steps}: need t_ref >= 1, steps >= 1 and t_ref + steps <= the windows' "
                         f"{velocity.shape[1]} frames (a shorter window would classify fewer steps without saying so)")
    span = velocity[:, t_ref - 1 : t_ref + steps]  # [W, steps + 1, N, 2]
    contact = wall_contacts(span).any(1)  # [W, N]
    rest = (span == 0).all(-1).all(1)  # [W, N]
    return torch.where(contact, 0, torch.where(rest, 2, 1))


def p1_by_class(centre_err: Tensor, const_err: Tensor, classes: Tensor, steps: int) -> dict[str, dict]:
    """Per ball class: 1000 x the mean centre error over its (window, ball) pairs and steps 1..steps, the constant
    predictor's on the same pairs, and the share of pairs. centre_err, const_err [W, T, N]; classes [W, N]."""
    out = {}
    for index, name in enumerate(BALL_CLASSES):
        mask = classes == index  # [W, N]
        pairs = int(mask.sum())
        model = centre_err[:, :steps].permute(0, 2, 1)[mask]  # [pairs, steps]
        const = const_err[:, :steps].permute(0, 2, 1)[mask]  # [pairs, steps]
        out[name] = {"share": pairs / mask.numel(),
                     "P1": 1000 * model.mean().item() if pairs else None,
                     "P1_constant": 1000 * const.mean().item() if pairs else None}
    return out


def by_ball_line(by_ball: dict[str, dict]) -> str:
    """One line of p1_by_class's result, for `simb eval`."""
    return "P1 by ball (steps 1-20; ratio to the constant predictor on the same balls, share of balls): " + "; ".join(
        f"{name} {c['P1']:.2f} ({c['P1'] / c['P1_constant']:.2f}, {100 * c['share']:.0f} %)" if c["P1"] is not None
        else f"{name} none (0 %)" for name, c in by_ball.items())
