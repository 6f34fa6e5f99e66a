"""MetaWorld's 50 scripted expert policies as torch ``torch.where`` cascades (:data:`POLICIES`).

Each function ports one policy of ``metaworld.policies`` (its ``if / elif`` cascade, first true
branch wins, float64 like the numpy originals, quirks kept): ``state`` (B, 39) ->
``(target hand position (B, 3), gain p, grab (B,))``. :mod:`clar_rl.envs.experts._batched` turns
them into actions (``p * (target - hand)``, the grab, cast to float32 and clipped) and is what
users call.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from clar_rl.envs._tasks import ALL_TASKS

__all__ = ["POLICIES"]


def _v(o: torch.Tensor, *xyz: float) -> torch.Tensor:
    return o.new_tensor(xyz)


def _xy(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a[:, :2] - b[:, :2]).norm(dim=-1)


def _dz(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a[:, 2] - b[:, 2]).abs()


def _cascade(branches: list[tuple[torch.Tensor, torch.Tensor]], default: torch.Tensor) -> torch.Tensor:
    """``if c0: v0 elif c1: v1 ... else: default`` for (B,) conditions and (B, k) values."""
    out = default
    for cond, val in reversed(branches):
        out = torch.where(cond[:, None], val, out)
    return out


def _approach(o: torch.Tensor, p: torch.Tensor, xy: float, lift: float, dz: float,
              *later: tuple[torch.Tensor, torch.Tensor], default: torch.Tensor) -> torch.Tensor:
    """MetaWorld's usual opening branches: ``lift`` above ``p`` until the hand is within ``xy`` of it
    in x-y, then down to ``p`` until within ``dz`` in z; then the ``later`` branches, else ``default``."""
    hand = o[:, :3]
    return _cascade([(_xy(hand, p) > xy, p + _v(o, 0.0, 0.0, lift)), (_dz(hand, p) > dz, p), *later], default)


def _grab(cond_open: torch.Tensor, open_value: float, closed_value: float) -> torch.Tensor:
    return torch.where(cond_open, cond_open.new_tensor(open_value, dtype=torch.float64),
                       cond_open.new_tensor(closed_value, dtype=torch.float64))


def _xyz(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor | float) -> torch.Tensor:
    if not torch.is_tensor(z):
        z = torch.full_like(x, z)
    return torch.stack([x, y, z], -1)


def _const(o: torch.Tensor, value: float) -> torch.Tensor:
    return torch.full_like(o[:, 0], value)


def _reach(o):
    return o[:, 36:39], 5.0, _const(o, 0.0)


def _lever_pull(o):
    lever = o[:, 4:7] + _v(o, 0.0, -0.055, 0.0)
    target = _approach(o, lever, 0.02, -0.1, 0.02, default=lever + _v(o, 0.0, 0.08, 0.02))
    return target, 25.0, _const(o, 1.0)


def _handle_pull(o):
    hand = o[:, :3]
    handle = o[:, 4:7] + _v(o, 0.0, -0.04, 0.0)
    # quirk kept: MetaWorld's second branch returns a scalar height, which numpy broadcasts to xyz
    target = _cascade(
        [(_xy(hand, handle) > 0.02, handle), (_dz(hand, handle) > 0.02, handle[:, 2:3].expand(-1, 3))],
        handle + _v(o, 0.0, 0.0, 0.1),
    )
    return target, 25.0, _const(o, 1.0)


def _peg_unplug_side(o):
    hand = o[:, :3]
    peg = o[:, 4:7] + _v(o, -0.02, 0.0, 0.035)
    target = _cascade(
        [(_xy(hand, peg) > 0.04, peg + _v(o, 0.0, 0.0, 0.2)),
         ((hand[:, 2] - 0.15).abs() > 0.02, _xyz(peg[:, 0], peg[:, 1], 0.15))],
        hand + _v(o, 0.01, 0.0, 0.0),
    )
    grab = _grab((_xy(hand, peg) > 0.04) | (_dz(hand, peg) > 0.15), -1.0, 0.1)
    return target, 25.0, grab


def _dial_turn(o):
    hand = o[:, :3]
    dial = o[:, 4:7] + _v(o, 0.05, 0.02, 0.09)
    target = _cascade(
        [(_xy(hand, dial) > 0.02, _xyz(dial[:, 0], dial[:, 1], 0.2)), (_dz(hand, dial) > 0.02, dial)],
        dial + _v(o, -0.05, 0.005, 0.0),
    )
    return target, 10.0, _const(o, 1.0)


def _hammer(o):
    hand = o[:, :3]
    puck = o[:, 4:7] + _v(o, -0.04, 0.0, -0.01)
    goal = _v(o, 0.24, 0.71, 0.11) + _v(o, -0.19, 0.0, 0.05)
    goal_b = goal.expand_as(hand)
    xz = (hand[:, [0, 2]] - goal[[0, 2]]).norm(dim=-1)
    target = _cascade(
        [(_xy(hand, puck) > 0.04, puck + _v(o, 0.0, 0.0, 0.1)),
         ((_dz(hand, puck) > 0.05) & (puck[:, 2] < 0.03), puck + _v(o, 0.0, 0.0, 0.03)),
         (xz > 0.02, _xyz(goal_b[:, 0], hand[:, 1], goal_b[:, 2]))],
        goal_b,
    )
    grab = _grab((_xy(hand, puck) > 0.04) | (_dz(hand, puck) > 0.1), 0.0, 0.8)
    return target, 10.0, grab


def _sweep_into(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    cube = obj + _v(o, -0.005, 0.0, 0.01)
    target = _approach(o, cube, 0.04, 0.3, 0.04, default=goal)
    grab = _grab((_xy(hand, obj) > 0.04) | (_dz(hand, obj) > 0.15), -1.0, 0.7)
    return target, 25.0, grab


def _bin_picking(o):
    hand = o[:, :3]
    cube = o[:, 4:7] + _v(o, 0.0, 0.0, 0.03)
    cube = torch.stack([cube[:, 0], cube[:, 1].clamp(max=0.725).clamp(min=0.675), cube[:, 2]], -1)
    bin_ = _v(o, 0.12, 0.7, 0.02).expand_as(hand)
    lift = torch.where((hand[:, 2] < 0.15)[:, None], hand + _v(o, 0.0, 0.0, 0.1), _xyz(bin_[:, 0], bin_[:, 1], 0.18))
    target = _approach(o, cube, 0.02, 0.15, 0.01, (_xy(hand, bin_) > 0.02, lift), default=bin_)
    grab = _grab((_xy(hand, cube) > 0.02) | (_dz(hand, cube) > 0.02), -1.0, 0.6)
    return target, 25.0, grab


def _push_wall(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    p = obj + _v(o, -0.005, 0.0, 0.0)
    x, y = p[:, 0], p[:, 1]
    around = (-0.1 <= x) & (x <= 0.3) & (0.65 <= y) & (y <= 0.75)
    past = (((-0.15 < x) & (x < 0.05)) | ((0.15 < x) & (x < 0.35))) & (0.695 <= y) & (y <= 0.755)
    target = _cascade(
        [(_xy(hand, p) > 0.02, p + _v(o, 0.0, 0.0, 0.2)), (_dz(hand, p) > 0.04, p + _v(o, 0.0, 0.0, 0.03)),
         (around, hand + _v(o, -1.0, 0.0, 0.0)), (past, hand + _v(o, 0.0, 1.0, 0.0))],
        goal,
    )
    grab = _grab((_xy(hand, obj) > 0.02) | (_dz(hand, obj) > 0.1), 0.0, 0.6)
    return target, 10.0, grab


def _box_close(o):
    hand = o[:, :3]
    lid = o[:, 4:7] + _v(o, 0.0, 0.0, 0.02)
    box = _xyz(o[:, 36], o[:, 37], 0.15)
    target = _cascade(
        [(_xy(hand, lid) > 0.01, _xyz(lid[:, 0], lid[:, 1], 0.2)), (_dz(hand, lid) > 0.05, lid),
         (_dz(hand, box) > 0.04, _xyz(hand[:, 0], hand[:, 1], box[:, 2]))],
        box,
    )
    grab = _grab((_xy(hand, lid) > 0.01) | (_dz(hand, lid) > 0.13), 0.5, 1.0)
    return target, 25.0, grab


def _assembly(o):
    hand = o[:, :3]
    wrench = o[:, 4:7] + _v(o, -0.02, 0.0, 0.0)
    peg = o[:, 36:39] + _v(o, 0.12, 0.0, 0.14)
    target = _cascade(
        [(_xy(hand, wrench) > 0.02, wrench + _v(o, 0.0, 0.0, 0.1)),
         (_xy(hand, peg) <= 0.02, peg + _v(o, 0.0, 0.0, -0.2)),
         (_dz(hand, wrench) > 0.05, wrench + _v(o, 0.0, 0.0, 0.03)),
         (_dz(hand, peg) > 0.04, _xyz(hand[:, 0], hand[:, 1], peg[:, 2]))],
        peg,
    )
    grab = _grab((_xy(hand, wrench) > 0.02) | (_dz(hand, wrench) > 0.12), 0.0, 0.6)
    return target, 10.0, grab


def _hand_insert(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    target = _cascade(
        [(_xy(hand, obj) > 0.02, obj + _v(o, 0.0, 0.0, 0.1)), (_dz(hand, obj) > 0.05, obj + _v(o, 0.0, 0.0, 0.03)),
         (_xy(hand, goal) > 0.04, _xyz(goal[:, 0], goal[:, 1], hand[:, 2]))],
        goal,
    )
    grab = _grab((_xy(hand, obj) > 0.02) | (_dz(hand, obj) > 0.1), 0.0, 0.65)
    return target, 10.0, grab


def _shelf_place(o):
    hand, obj = o[:, :3], o[:, 4:7]
    block = obj + _v(o, -0.005, 0.0, 0.015)
    shelf_x = o[:, 36]
    target = _approach(
        o, block, 0.04, 0.3, 0.04,
        ((hand[:, 0] - shelf_x).abs() > 0.02, _xyz(shelf_x, hand[:, 1], 0.3)),
        (hand[:, 2] < 0.30, hand + _v(o, 0.0, 0.0, 0.30)),
        default=hand + _v(o, 0.0, 0.05, 0.0),
    )
    grab = _grab((_xy(hand, obj) > 0.04) | (_dz(hand, obj) > 0.15), -1.0, 0.7)
    return target, 25.0, grab


def _pick_place_wall(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    puck = obj + _v(o, -0.005, 0.0, 0.0)
    in_box = (-0.15 <= hand[:, 0]) & (hand[:, 0] <= 0.35) & (0.60 <= hand[:, 1]) & (hand[:, 1] <= 0.80)
    target = _cascade(
        [(_xy(hand, puck) > 0.015, puck + _v(o, 0.0, 0.0, 0.1)),
         ((_dz(hand, puck) > 0.04) & (puck[:, 2] < 0.03), puck + _v(o, 0.0, 0.0, 0.03)),
         (in_box & (hand[:, 2] < 0.25), hand + _v(o, 0.0, 0.0, 1.0)),
         (in_box & (hand[:, 2] < 0.35), _xyz(goal[:, 0], goal[:, 1], hand[:, 2])),
         (_dz(hand, goal) > 0.01, _xyz(hand[:, 0], hand[:, 1], goal[:, 2]))],
        goal,
    )
    grab = _grab((_xy(hand, obj) > 0.015) | (_dz(hand, obj) > 0.1), 0.0, 0.9)
    return target, 10.0, grab


def _disassemble(o):
    hand = o[:, :3]
    wrench = o[:, 4:7] + _v(o, -0.02, 0.0, 0.01)
    target = _approach(o, wrench, 0.02, 0.1, 0.03, default=hand + _v(o, 0.0, 0.0, 0.1))
    grab = _grab((_xy(hand, wrench) > 0.02) | (_dz(hand, wrench) > 0.07), 0.0, 0.8)
    return target, 10.0, grab


def _door_close(o):
    hand, goal = o[:, :3], o[:, 36:39]
    door = o[:, 4:7] + _v(o, 0.05, 0.12, 0.1)
    right_of_handle = hand[:, 0] > door[:, 0]
    target = _cascade(
        [(right_of_handle & (hand[:, 2] < door[:, 2] + 0.2), _xyz(hand[:, 0], hand[:, 1], door[:, 2] + 0.25)),
         (right_of_handle, _xyz(door[:, 0] - 0.02, door[:, 1], hand[:, 2])),
         (_dz(hand, door) > 0.04, door + _v(o, -0.02, 0.0, 0.0))],
        goal,
    )
    return target, 25.0, _const(o, 1.0)


def _door_open(o):
    hand = o[:, :3]
    door = o[:, 4:7] + _v(o, -0.05, 0.0, 0.0)  # MetaWorld: pos_door[0] -= 0.05
    target = _cascade(
        [(_xy(hand, door) > 0.12, door + _v(o, 0.06, 0.02, 0.2)),
         (_dz(hand, door) > 0.04, door + _v(o, 0.06, 0.02, 0.0))],
        door,
    )
    return target, 25.0, _const(o, 1.0)


def _door_lock(o):
    hand = o[:, :3]
    lock = o[:, 4:7] + _v(o, -0.02, -0.02, 0.0)
    far = _xy(hand, lock) > 0.02
    target = _cascade(
        [(far & (hand[:, 2] < 0.25), hand + _v(o, 0.0, -0.1, 0.1)), (far, lock + _v(o, 0.0, 0.0, 0.3)),
         (_dz(hand, lock) > 0.02, lock)],
        lock + _v(o, -0.1, 0.0, -0.1),
    )
    return target, 25.0, _const(o, -1.0)


def _door_unlock(o):
    hand = o[:, :3]
    lock = o[:, 4:7] + _v(o, -0.04, -0.02, -0.03)
    far = _xy(hand, lock) > 0.02
    target = _cascade(
        [(far & (hand[:, 2] > 0.15), hand + _v(o, 0.0, -0.1, -0.1)), (far, lock)], lock + _v(o, 0.1, 0.0, 0.01)
    )
    return target, 25.0, _const(o, 1.0)


def _drawer_close(o):
    hand = o[:, :3]
    drawer = o[:, 4:7] + _v(o, 0.0, 0.0, -0.02)
    in_front = hand[:, 1] > drawer[:, 1]
    target = _cascade(
        [(in_front & (hand[:, 2] < drawer[:, 2] + 0.23), _xyz(hand[:, 0], hand[:, 1], drawer[:, 2] + 0.5)),
         (in_front, drawer + _v(o, 0.0, -0.075, 0.23)),
         (_dz(hand, drawer) > 0.04, drawer + _v(o, 0.0, -0.075, 0.0))],
        drawer,
    )
    return target, 25.0, _const(o, 1.0)


def _drawer_open(o):
    """The one policy whose gain changes by branch: p is (B, 1)."""
    hand = o[:, :3]
    drawer = o[:, 4:7] + _v(o, 0.0, 0.0, -0.02)
    far, high = _xy(hand, drawer) > 0.06, _dz(hand, drawer) > 0.04
    target = _cascade([(far, drawer + _v(o, 0.0, 0.0, 0.3)), (high, drawer)], drawer + _v(o, 0.0, -0.06, 0.0))
    p = torch.where(far | high, 4.0, 50.0).to(o.dtype)[:, None]
    return target, p, _const(o, -1.0)


def _faucet(dx, push_x):
    """faucet-close / faucet-open: the same policy up to the grip offset and the push direction."""

    def policy(o):
        faucet = o[:, 4:7] + _v(o, dx, 0.0, 0.03)
        target = _approach(o, faucet, 0.04, 0.1, 0.04, default=faucet + _v(o, push_x, 0.05, 0.0))
        return target, 25.0, _const(o, 1.0)

    return policy


def _window(dx, lift, push_x):
    """window-close / window-open: the same policy up to the grip offset, lift and push direction."""

    def policy(o):
        window = o[:, 4:7] + _v(o, dx, -0.03, -0.08)
        target = _approach(o, window, 0.04, lift, 0.02, default=window + _v(o, push_x, 0.0, 0.0))
        return target, 25.0, _const(o, 1.0)

    return policy


def _basketball(o):
    hand, ball = o[:, :3], o[:, 4:7]
    ball_up = ball + _v(o, 0.0, 0.0, 0.01)
    hoop = _xyz(o[:, 36], torch.full_like(o[:, 36], 0.875), 0.35)
    target = _approach(
        o, ball_up, 0.04, 0.3, 0.025,
        (_dz(ball_up, hoop) > 0.025, _xyz(hand[:, 0], hand[:, 1], 0.35)),
        default=hoop,
    )
    grab = _grab((_xy(hand, ball) > 0.04) | (_dz(hand, ball) > 0.15), -1.0, 0.6)
    return target, 25.0, grab


def _peg_insert_side(o):
    hand, peg = o[:, :3], o[:, 4:7]
    hole = _xyz(torch.full_like(o[:, 37], -0.35), o[:, 37], 0.16)
    yz = (peg[:, 1:] - hole[:, 1:]).norm(dim=-1)
    target = _approach(o, peg, 0.04, 0.3, 0.025, (yz > 0.03, hole + _v(o, 0.4, 0.0, 0.0)), default=hole)
    grab = _grab((_xy(hand, peg) > 0.04) | (_dz(hand, peg) > 0.15), -1.0, 0.6)
    return target, 25.0, grab


def _pick_out_of_hole(o):
    hand, goal = o[:, :3], o[:, 36:39]
    puck = o[:, 4:7] + _v(o, 0.0, 0.0, 0.02)
    target = _approach(
        o, puck, 0.02, 0.15, 0.01,
        (_dz(hand, goal) > 0.04, _xyz(hand[:, 0], hand[:, 1], goal[:, 2])),
        default=goal,
    )
    grab = _grab((_xy(hand, puck) > 0.02) | (_dz(hand, puck) > 0.15), 0.0, 0.1)
    return target, 25.0, grab


def _pick_place(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    puck = obj + _v(o, -0.005, 0.0, 0.0)
    target = _cascade(
        [(_xy(hand, puck) > 0.02, puck + _v(o, 0.0, 0.0, 0.1)),
         ((_dz(hand, puck) > 0.05) & (puck[:, 2] < 0.04), puck + _v(o, 0.0, 0.0, 0.03)),
         (o[:, 3] > 0.73, hand)],  # wait for the gripper to close
        goal,
    )
    grab = _grab((hand - obj).norm(dim=-1) < 0.07, 1.0, 0.0)  # 3-D distance, unlike the others
    return target, 10.0, grab


def _plate_slide(o):
    puck = o[:, 4:7] + _v(o, 0.0, -0.055, 0.03)
    target = _approach(o, puck, 0.03, 0.1, 0.04, default=_xyz(o[:, 36], torch.full_like(o[:, 36], 0.9), puck[:, 2]))
    return target, 10.0, _const(o, -1.0)


def _plate_slide_back(o):
    hand = o[:, :3]
    puck = o[:, 4:7] + _v(o, 0.0, -0.065, 0.025)
    y055 = _const(o, 0.55)
    target = _approach(
        o, puck, 0.01, 0.1, 0.04,
        (hand[:, 1] > 0.7, hand + _v(o, 0.0, -0.1, 0.0)),
        (hand[:, 1] > 0.6, _xyz(torch.full_like(y055, 0.15), y055, hand[:, 2])),
        default=_xyz(hand[:, 0] - 0.1, y055, hand[:, 2]),
    )
    return target, 10.0, _const(o, -1.0)


def _plate_slide_back_side(o):
    hand = o[:, :3]
    puck = o[:, 4:7] + _v(o, 0.023, 0.0, 0.025)
    target = _approach(
        o, puck, 0.01, 0.07, 0.04,
        default=_xyz(hand[:, 0] + 0.1, _const(o, 0.6), hand[:, 2]),
    )
    return target, 10.0, _const(o, 1.0)


def _plate_slide_side(o):
    hand = o[:, :3]
    puck = o[:, 4:7] + _v(o, 0.07, 0.0, -0.005)
    target = _approach(
        o, puck, 0.04, 0.1, 0.04,
        (hand[:, 0] > -0.2, _xyz(hand[:, 0] - 0.1, _const(o, 0.6), hand[:, 2])),
        default=puck + _v(o, -0.1, 0.0, 0.0),
    )
    return target, 25.0, _const(o, 1.0)


def _isclose(a: torch.Tensor, b: torch.Tensor, atol: float) -> torch.Tensor:
    """``np.isclose(a, b, atol=atol)`` for finite values (numpy's default ``rtol=1e-5`` included)."""
    return (a - b).abs() <= atol + 1e-5 * b.abs()


def _button_press(o):
    hand = o[:, :3]
    button = o[:, 4:7] + _v(o, 0.0, 0.0, -0.07)
    aligned = _isclose(hand[:, 0], button[:, 0], 0.02) & _isclose(hand[:, 2], button[:, 2], 0.02)
    target = _cascade(
        [(~aligned, _xyz(button[:, 0], hand[:, 1] - 0.1, button[:, 2]))],
        _xyz(button[:, 0], button[:, 1] + 0.02, button[:, 2]),
    )
    return target, 25.0, _const(o, 0.0)


def _button_press_topdown(o):
    hand, button = o[:, :3], o[:, 4:7]
    target = _cascade([(_xy(hand, button) > 0.04, button + _v(o, 0.0, 0.0, 0.1))], button)
    return target, 25.0, _const(o, 1.0)


def _button_press_topdown_wall(o):
    hand = o[:, :3]
    button = o[:, 4:7] + _v(o, 0.0, -0.06, 0.0)
    target = _cascade([(_xy(hand, button) > 0.04, button + _v(o, 0.0, 0.0, 0.1))], button)
    return target, 25.0, _const(o, -1.0)


def _button_press_wall(o):
    hand = o[:, :3]
    button = o[:, 4:7] + _v(o, 0.0, 0.0, 0.04)
    off_x = (hand[:, 0] - button[:, 0]).abs() > 0.02
    far_y = button[:, 1] - hand[:, 1] > 0.09
    off_z = _dz(hand, button) > 0.02
    target = _cascade(
        [(off_x, _xyz(button[:, 0], hand[:, 1], 0.3)), (far_y, _xyz(button[:, 0], button[:, 1], 0.3)),
         (off_z, button + _v(o, 0.0, -0.05, 0.0))],
        button + _v(o, 0.0, -0.02, 0.0),
    )
    return target, 15.0, _grab(off_x | far_y | off_z, 1.0, -1.0)


def _coffee_button(o):
    hand = o[:, :3]
    button = o[:, 4:7] + _v(o, 0.0, 0.0, -0.07)
    xz = (hand[:, [0, 2]] - button[:, [0, 2]]).norm(dim=-1)
    target = _cascade(
        [(xz > 0.02, _xyz(button[:, 0], hand[:, 1], button[:, 2]))], button + _v(o, 0.0, 0.2, 0.0)
    )
    return target, 10.0, _const(o, -1.0)


def _coffee_pull(o):
    hand, goal = o[:, :3], o[:, 36:39]
    mug = o[:, 4:7] + _v(o, -0.005, 0.0, 0.05)
    target = _approach(o, mug, 0.06, 0.15, 0.02, default=goal)
    handle = o[:, 4:7] + _v(o, 0.01, 0.0, 0.05)  # the grab test uses another offset
    grab = _grab((_xy(hand, handle) > 0.06) | (_dz(hand, handle) > 0.1), -1.0, 0.7)
    return target, 10.0, grab


def _coffee_push(o):
    hand, goal = o[:, :3], o[:, 36:39]
    mug = o[:, 4:7] + _v(o, 0.01, 0.0, 0.05)
    target = _approach(o, mug, 0.06, 0.2, 0.02, default=_xyz(goal[:, 0], goal[:, 1], 0.1))
    grab = _grab((_xy(hand, mug) > 0.06) | (_dz(hand, mug) > 0.1), -1.0, 0.5)
    return target, 10.0, grab


def _handle_press(o):
    hand = o[:, :3]
    handle = o[:, 4:7] + _v(o, 0.0, -0.02, 0.0)
    target = _cascade([(_xy(hand, handle) > 0.02, handle + _v(o, 0.0, 0.0, 0.2))], handle + _v(o, 0.0, 0.0, -0.5))
    return target, 25.0, _const(o, -1.0)


def _handle_press_side(o):
    hand, handle = o[:, :3], o[:, 4:7]
    target = _cascade([(_xy(hand, handle) > 0.02, handle + _v(o, 0.0, 0.0, 0.2))], handle + _v(o, 0.0, 0.0, -0.5))
    return target, 25.0, _const(o, 1.0)


def _handle_pull_side(o):
    hand, handle = o[:, :3], o[:, 4:7]
    target = _approach(o, handle, 0.04, 0.1, 0.03, default=handle + _v(o, 0.0, 0.0, 1.0))
    grab = _grab((_xy(hand, handle) > 0.04) | (_dz(hand, handle) > 0.04), 0.0, 0.6)
    return target, 25.0, grab


def _push(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    puck = obj + _v(o, -0.005, 0.0, 0.0)
    target = _cascade(
        [(_xy(hand, puck) > 0.02, puck + _v(o, 0.0, 0.0, 0.2)), (_dz(hand, puck) > 0.04, puck + _v(o, 0.0, 0.0, 0.03))],
        goal,
    )
    grab = _grab((_xy(hand, obj) > 0.02) | (_dz(hand, obj) > 0.10), 0.0, 0.6)
    return target, 10.0, grab


def _push_back(o):
    hand, puck, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    quirk = _xyz(goal[:, 0], goal[:, 1], goal[:, 2] + hand[:, 2])  # quirk kept: goal z + hand z
    target = _approach(o, puck, 0.04, 0.3, 0.055, default=quirk)
    grab = _grab((_xy(hand, puck) > 0.04) | (_dz(hand, puck) > 0.05), 0.0, 0.9)
    return target, 10.0, grab


def _reach_wall(o):
    hand, goal = o[:, :3], o[:, 36:39]
    x, y = hand[:, 0], hand[:, 1]
    at_wall = (-0.1 <= x) & (x <= 0.3) & (0.60 <= y) & (y <= 0.80) & (hand[:, 2] < 0.25)
    target = torch.where(at_wall[:, None], goal + _v(o, 0.0, 0.0, 1.0), goal)
    return target, 5.0, _const(o, 0.0)


def _soccer(o):
    hand, goal = o[:, :3], o[:, 36:39]
    ball = o[:, 4:7] + _v(o, 0.0, 0.0, 0.03)
    desired_z = torch.where(_xy(hand, ball) < 0.02, o.new_tensor(0.1), o.new_tensor(0.03))
    side = _cascade(
        [(ball[:, 0] - goal[:, 0] < -0.05, ball + _v(o, -0.03, 0.0, 0.0)),
         (ball[:, 0] - goal[:, 0] > 0.05, ball + _v(o, 0.03, 0.0, 0.0))],
        ball + _v(o, 0.0, -0.03, 0.0),
    )
    push = _xyz(side[:, 0], side[:, 1], desired_z)
    target = torch.where(((hand - push).norm(dim=-1) > 0.01)[:, None], push, ball)
    return target, 25.0, _const(o, 1.0)


def _stick(o, stick, thermos, goal):
    """Stick-pull/-push cascade: grab the stick, line it up with the thermos, then go to the goal."""
    hand = o[:, :3]
    to_thermos = _approach(
        o, stick, 0.02, 0.1, 0.02,
        ((stick[:, 1] - thermos[:, 1]).abs() > 0.02, _xyz(stick[:, 0], thermos[:, 1], stick[:, 2])),
        ((stick[:, 2] - thermos[:, 2]).abs() > 0.02, _xyz(stick[:, 0], thermos[:, 1], thermos[:, 2])),
        default=thermos,
    )
    target = torch.where(((stick[:, 0] - thermos[:, 0]).abs() > 0.04)[:, None], to_thermos, goal)
    grab = _grab((_xy(hand, stick) > 0.02) | (_dz(hand, stick) > 0.1), -1.0, 0.7)
    return target, grab


def _stick_pull(o):
    stick = o[:, 4:7] + _v(o, -0.015, 0.0, 0.03)
    thermos = o[:, 11:14] + _v(o, -0.015, 0.0, 0.03)
    target, grab = _stick(o, stick, thermos, o[:, 36:39] + _v(o, -0.05, 0.0, 0.0))
    return target, 25.0, grab


def _stick_push(o):
    stick = o[:, 4:7] + _v(o, 0.015, 0.0, 0.03)
    target, grab = _stick(o, stick, o[:, 11:14], o[:, 36:39] + _v(o, 0.0, 0.0, 0.132))
    return target, 10.0, grab


def _sweep(o):
    hand, obj, goal = o[:, :3], o[:, 4:7], o[:, 36:39]
    cube = obj + _v(o, 0.0, 0.0, 0.015)
    left = hand[:, 0] < 0.2
    target = _cascade(
        [(left & (_xy(hand, cube) > 0.04), cube + _v(o, 0.0, 0.0, 0.3)), (left & (_dz(hand, cube) > 0.04), cube)],
        goal + _v(o, 0.0, 0.0, 0.1),
    )
    # -1 away from the cube, 0.7 while it is left of x = 0.4, then -1 again (let go)
    grab = _grab((_xy(hand, obj) > 0.04) | (_dz(hand, obj) > 0.15) | ~(obj[:, 0] < 0.4), -1.0, 0.7)
    return target, 25.0, grab


_faucet_close, _faucet_open = _faucet(0.04, -0.1), _faucet(-0.04, 0.1)
_window_close, _window_open = _window(0.03, 0.25, -0.1), _window(-0.03, 0.3, 0.1)

#: Task name -> its policy, the function above named after the task (``"bin-picking"``:
#: ``_bin_picking``): ``policy(state (B, 39) float64) -> (target (B, 3), gain, grab (B,))``.
POLICIES: dict[str, Callable] = {task: globals()["_" + task.replace("-", "_")] for task in ALL_TASKS}
