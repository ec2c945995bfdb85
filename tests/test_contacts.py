"""P1 by ball class: wall and bar contacts read from velocities against the NumPy reference's own record of them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import reference as ref
from agents_free_training.contacts import BALL_CLASSES, ball_classes, by_ball_line, p1_by_class, wall_contacts
from kernels import BilliardSim, preset, split_stream


@pytest.mark.parametrize("name", ["simb", "simb-border", "simb-split"])
def test_wall_contacts_are_the_reference_wall_and_bar_rule(name):
    # Every frame of 200 random scenes, stepped by the reference from the kernel's own state: a ball has a contact
    # exactly when the wall or bar rule changed its velocity and no pair exchange did too.
    cfg = preset(name)
    S, T = 200, 100
    sim = BilliardSim(cfg, S, frames=1, outputs=("pixels",))
    sim.reset(3, split_stream("test"), torch.arange(S), 0)
    borders, bar = sim.borders.numpy().copy(), sim.bar_center.numpy().copy()
    velocities, expected = [sim.state_velocity.numpy().astype(np.float32)], []
    for _ in range(T - 1):
        events = {}
        ref.step_frame(cfg, sim.state_position.numpy(), sim.state_velocity.numpy(), borders, bar, events)
        expected.append(events["wall"] & ~events["pair"])  # [S, N]
        sim.step()
        velocities.append(sim.state_velocity.numpy().astype(np.float32))  # as a dataset stores them
    found = wall_contacts(torch.from_numpy(np.stack(velocities, 1))).numpy()  # [S, T - 1, N]
    expected = np.stack(expected, 1)
    assert expected.sum() > 100  # the scenes do hit walls
    np.testing.assert_array_equal(found, expected)


def test_ball_classes_count_moves_into_steps_1_to_20_only():
    t_ref, steps, L = 4, 20, 44
    v = torch.zeros(5, L, 3, 2)  # [W, L, N, 2]
    v[:, :, 0] = torch.tensor([2.0, 1.0])  # ball 0 moves freely in every window
    v[0, 10:, 1] = torch.tensor([-3.0, 0.5])  # window 0, ball 1: struck by a pair exchange (sizes change)
    v[1, :, 2] = torch.tensor([1.0, 1.0])
    v[1, 12:, 2] = torch.tensor([-1.0, 1.0])  # window 1, ball 2: wall contact in the move 11 -> 12 (step 8)
    v[2, :, 2] = torch.tensor([1.0, 1.0])
    v[2, 3:, 2] = torch.tensor([1.0, -1.0])  # window 2: the move 2 -> 3 is among the references: no contact
    v[3, :, 2] = torch.tensor([1.0, 1.0])
    v[3, 23:, 2] = torch.tensor([-1.0, -1.0])  # window 3: a corner in the move 22 -> 23, which shapes step 20
    v[4, :, 2] = torch.tensor([1.0, 1.0])
    v[4, 24:, 2] = torch.tensor([-1.0, 1.0])  # window 4: the move 23 -> 24 shapes step 21 (frame 24): not P1's
    got = ball_classes(v, t_ref, steps)
    contact, free, rest = (BALL_CLASSES.index(c) for c in ("contact", "free", "rest"))
    assert got[:, 0].tolist() == [free] * 5
    assert got[0, 1] == free and (got[1:, 1] == rest).all()
    assert got[:, 2].tolist() == [rest, contact, free, contact, free]


def test_p1_by_class_is_the_mean_over_each_class_pairs():
    gen = torch.Generator().manual_seed(0)
    W, T, N, steps = 30, 40, 3, 20
    err, const = torch.rand(W, T, N, generator=gen), torch.rand(W, T, N, generator=gen)
    classes = torch.randint(0, 2, (W, N), generator=gen)  # no ball at rest
    got = p1_by_class(err, const, classes, steps)
    for index, name in enumerate(BALL_CLASSES):
        pairs = [(w, n) for w in range(W) for n in range(N) if classes[w, n] == index]
        assert got[name]["share"] == len(pairs) / (W * N)
        if not pairs:
            assert got[name]["P1"] is None and got[name]["P1_constant"] is None
            continue
        slow = 1000 * np.mean([err[w, :steps, n].numpy() for w, n in pairs])
        assert got[name]["P1"] == pytest.approx(slow, rel=1e-6)
        assert got[name]["P1_constant"] == pytest.approx(1000 * np.mean([const[w, :steps, n].numpy() for w, n in pairs]), rel=1e-6)
    assert got["rest"]["share"] == 0.0
    # The shares weight the classes back to P1 over every ball.
    whole = sum(c["share"] * c["P1"] for c in got.values() if c["P1"] is not None)
    assert whole == pytest.approx(1000 * err[:, :steps].mean().item(), rel=1e-5)


@pytest.mark.parametrize("shape,t_ref,steps,match", [
    ((5, 23, 3, 2), 4, 20, "t_ref \\+ steps <= the windows' 23 frames"),
    ((5, 44, 3, 2), 0, 20, "need t_ref >= 1"),
    ((5, 44, 3), 4, 20, "must be \\[windows, frames, balls, 2\\]"),
])
def test_ball_classes_refuse_windows_too_short_or_misshapen(shape, t_ref, steps, match):
    # A slice past the window's end is silently shorter, so fewer steps would be classified: refused instead.
    with pytest.raises(ValueError, match=match):
        ball_classes(torch.zeros(shape), t_ref, steps)


def test_by_ball_line_names_an_empty_class_instead_of_dividing_by_none():
    classes = torch.zeros(4, 3, dtype=torch.int64)  # every ball in contact: free and rest are empty
    got = by_ball_line(p1_by_class(torch.full((4, 20, 3), 0.05), torch.full((4, 20, 3), 0.1), classes, 20))
    assert got.endswith("contact 50.00 (0.50, 100 %); free none (0 %); rest none (0 %)"), got
