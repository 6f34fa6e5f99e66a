"""MetaWorld v3 task names, the paper's evaluation split, natural-language instructions and
per-task workspace crop boxes.

Task names are MetaWorld's v3 names without the ``-v3`` suffix (``"reach"``, ``"bin-picking"``).
Every function of :mod:`clar_rl.envs` accepts both ``"reach"`` and ``"reach-v3"``; use
:func:`normalize_task` to get the canonical form. This module does not import MetaWorld.
"""

from __future__ import annotations

import difflib

__all__ = [
    "ALL_TASKS",
    "EVAL_TASKS",
    "EVAL_TASKS_BY_DIFFICULTY",
    "EXTRA_INSTRUCTIONS",
    "PRETRAIN_TASKS",
    "TASK_DESCRIPTIONS",
    "TASK_WORKSPACES",
    "WORKSPACE_DEFAULT",
    "metaworld_name",
    "normalize_task",
    "task_instructions",
    "workspace_for_task",
]

#: Three short instructions per task (for language-conditioned policies and text teachers).
TASK_DESCRIPTIONS: dict[str, list[str]] = {
    "assembly": [
        "pick up the nut and place it onto the peg",
        "put the ring-shaped nut over the upright peg",
        "assemble the nut onto the peg",
    ],
    "basketball": [
        "pick up the ball and dunk it into the basket",
        "grab the basketball and put it through the hoop",
        "score the ball in the basket",
    ],
    "bin-picking": [
        "pick up the cube and place it into the other bin",
        "move the block from one bin to the target bin",
        "grasp the cube in the bin and drop it in the second bin",
    ],
    "box-close": [
        "grab the lid and close the box",
        "pick up the box lid and put it on the box",
        "place the cover on top of the box",
    ],
    "button-press": [
        "press the button forward",
        "push the button on the wall",
        "move forward and press the button in",
    ],
    "button-press-topdown": [
        "push the button down",
        "press the button from the top",
        "move down and press the button",
    ],
    "button-press-topdown-wall": [
        "push the button down behind the wall",
        "press the button from above next to the wall",
        "reach over the wall and press the button down",
    ],
    "button-press-wall": [
        "press the button behind the small wall",
        "reach past the wall and push the button",
        "push the button that is blocked by a wall",
    ],
    "coffee-button": [
        "push the button on the coffee machine",
        "press the coffee machine button",
        "start the coffee machine by pressing its button",
    ],
    "coffee-pull": [
        "pull the mug away from the coffee machine",
        "slide the cup out from under the coffee machine",
        "move the mug back from the machine to the target",
    ],
    "coffee-push": [
        "push the mug under the coffee machine",
        "slide the cup into the coffee machine",
        "move the mug forward below the spout",
    ],
    "dial-turn": [
        "rotate the dial",
        "turn the knob around",
        "spin the dial to the target angle",
    ],
    "disassemble": [
        "pick the nut up off the peg",
        "lift the ring-shaped nut off the peg",
        "remove the nut from the peg",
    ],
    "door-close": [
        "close the door",
        "push the open door shut",
        "swing the door closed",
    ],
    "door-lock": [
        "lock the door by turning the lock down",
        "rotate the door lock to the locked position",
        "turn the lock knob down",
    ],
    "door-open": [
        "open the door",
        "pull the door handle and open the door",
        "swing the door open",
    ],
    "door-unlock": [
        "unlock the door by turning the lock",
        "rotate the door lock to the unlocked position",
        "turn the lock knob up",
    ],
    "drawer-close": [
        "close the drawer",
        "push the drawer shut",
        "slide the open drawer closed",
    ],
    "drawer-open": [
        "open the drawer",
        "pull the drawer out by its handle",
        "slide the drawer open",
    ],
    "faucet-close": [
        "close the faucet",
        "turn the faucet handle to shut off the water",
        "rotate the tap handle to the closed position",
    ],
    "faucet-open": [
        "open the faucet",
        "turn the faucet handle to let the water run",
        "rotate the tap handle to the open position",
    ],
    "hammer": [
        "pick up the hammer and hit the nail",
        "grab the hammer and drive the nail into the wall",
        "hammer the nail in",
    ],
    "hand-insert": [
        "put the gripper into the hole",
        "insert the hand into the hole in the table",
        "move the hand down into the target hole",
    ],
    "handle-press": [
        "press the handle down",
        "push the handle downward",
        "move down and press the handle",
    ],
    "handle-press-side": [
        "press the handle down from the side",
        "push down the handle that faces sideways",
        "press the side handle down",
    ],
    "handle-pull": [
        "pull the handle up",
        "lift the handle upward",
        "grab under the handle and raise it",
    ],
    "handle-pull-side": [
        "pull the handle up from the side",
        "lift the sideways handle upward",
        "raise the side handle",
    ],
    "lever-pull": [
        "pull the lever up",
        "lift the lever",
        "rotate the lever upward",
    ],
    "peg-insert-side": [
        "insert the peg into the hole from the side",
        "pick up the peg and push it sideways into the hole",
        "put the peg in the side hole",
    ],
    "peg-unplug-side": [
        "unplug the peg from the side",
        "pull the peg out of the hole sideways",
        "remove the plugged peg from the box",
    ],
    "pick-out-of-hole": [
        "pick the peg out of the hole",
        "lift the peg up out of the hole",
        "grasp the peg in the hole and raise it to the goal",
    ],
    "pick-place": [
        "pick up the puck and place it at the goal",
        "grab the puck and move it to the target",
        "lift the object and put it down at the goal",
    ],
    "pick-place-wall": [
        "pick up the puck and place it at the goal behind the wall",
        "lift the object over the wall and put it down at the target",
        "grab the puck and carry it over the wall to the goal",
    ],
    "plate-slide": [
        "slide the plate into the goal",
        "push the plate forward into the cabinet",
        "move the plate into the target slot",
    ],
    "plate-slide-back": [
        "slide the plate back out of the cabinet",
        "pull the plate backward to the goal",
        "get the plate out of the cabinet",
    ],
    "plate-slide-back-side": [
        "slide the plate sideways out of the cabinet",
        "pull the plate out of the cabinet from the side",
        "move the plate sideways back to the goal",
    ],
    "plate-slide-side": [
        "slide the plate sideways into the cabinet",
        "push the plate into the cabinet from the side",
        "move the plate sideways into the goal",
    ],
    "push": [
        "push the puck to the goal",
        "slide the object across the table to the target",
        "push the block to the goal position",
    ],
    "push-back": [
        "push the puck backward to the goal",
        "slide the object back toward the robot",
        "pull the block back to the target",
    ],
    "push-wall": [
        "push the puck around the wall to the goal",
        "slide the object past the wall to the target",
        "push the block to the goal behind the wall",
    ],
    "reach": [
        "reach the goal position",
        "move the gripper to the target",
        "put the hand at the goal",
    ],
    "reach-wall": [
        "reach the goal behind the wall",
        "move the gripper over the wall to the target",
        "put the hand at the goal past the wall",
    ],
    "shelf-place": [
        "pick up the block and place it on the shelf",
        "put the cube onto the shelf",
        "lift the object and set it on the shelf",
    ],
    "soccer": [
        "kick the ball into the goal",
        "push the soccer ball into the net",
        "score a goal with the ball",
    ],
    "stick-pull": [
        "grab the stick and pull the container with it",
        "use the stick to drag the bottle to the goal",
        "pick up the stick and pull the object back",
    ],
    "stick-push": [
        "grab the stick and push the container with it",
        "use the stick to push the bottle to the goal",
        "pick up the stick and push the object forward",
    ],
    "sweep": [
        "sweep the puck off the table",
        "push the object off the edge of the table",
        "sweep the block away to the side",
    ],
    "sweep-into": [
        "sweep the puck into the hole",
        "push the object into the goal hole",
        "slide the block into the hole in the table",
    ],
    "window-close": [
        "close the window",
        "slide the window shut",
        "push the window closed sideways",
    ],
    "window-open": [
        "open the window",
        "slide the window open",
        "push the window open sideways",
    ],
}


#: The 50 MetaWorld v3 tasks (sorted, without the ``-v3`` suffix).
ALL_TASKS: tuple[str, ...] = tuple(TASK_DESCRIPTIONS)

#: The paper's 15 evaluation tasks, by difficulty (CLAR main table).
EVAL_TASKS_BY_DIFFICULTY: dict[str, tuple[str, ...]] = {
    "easy": ("reach", "lever-pull", "handle-pull", "peg-unplug-side", "dial-turn"),
    "medium": ("hammer", "sweep-into", "bin-picking", "push-wall", "box-close"),
    "hard": ("assembly", "hand-insert", "shelf-place", "pick-place-wall", "disassemble"),
}

#: The paper's 15 evaluation tasks, easy -> medium -> hard, in the table's order.
EVAL_TASKS: tuple[str, ...] = tuple(t for ts in EVAL_TASKS_BY_DIFFICULTY.values() for t in ts)

#: The other 35 tasks (available e.g. for pre-training data), in :data:`ALL_TASKS` order.
PRETRAIN_TASKS: tuple[str, ...] = tuple(t for t in ALL_TASKS if t not in EVAL_TASKS)


#: Three more instructions for the tasks of the paper's language experiments (the 15 evaluation
#: tasks and button-press), so that a language-conditioned policy sees six per task as in the
#: paper. Kept apart from :data:`TASK_DESCRIPTIONS` (the text teacher's targets in pre-training,
#: which the shipped checkpoint was trained on). :func:`task_instructions` joins the two.
EXTRA_INSTRUCTIONS: dict[str, list[str]] = {
    "reach": ["bring the end effector to the goal point", "go to the target location", "reach out to the goal"],
    "lever-pull": ["raise the lever arm", "pull the lever towards the top", "swing the lever up"],
    "handle-pull": ["pull up on the handle", "raise the handle from below", "lift the handle to the top"],
    "peg-unplug-side": ["slide the peg out of its socket", "take the peg out to the side", "extract the peg sideways"],
    "dial-turn": ["twist the dial", "turn the dial clockwise", "rotate the knob on the dial"],
    "hammer": ["use the hammer on the nail", "strike the nail with the hammer", "drive the nail in with the hammer"],
    "sweep-into": ["push the puck into the hole in the table", "sweep the block into the goal", "slide the puck into the opening"],
    "bin-picking": ["transfer the cube to the other bin", "carry the block into the second bin", "move the cube between the bins"],
    "push-wall": ["push the puck past the wall", "slide the puck around the wall to the target", "move the block behind the wall"],
    "box-close": ["close the box with its lid", "put the lid on the box", "cover the box"],
    "assembly": ["slide the nut down onto the peg", "fit the ring over the peg", "place the nut around the peg"],
    "hand-insert": ["lower the gripper into the hole", "reach down into the hole", "put the hand in the opening"],
    "shelf-place": ["place the block on the shelf", "move the cube up onto the shelf", "set the block onto the shelf"],
    "pick-place-wall": ["carry the puck over the wall to the target", "lift the puck over the wall and place it", "move the puck across the wall"],
    "disassemble": ["take the nut off the peg", "pull the nut up off the peg", "lift the nut away from the peg"],
    "button-press": ["push the button in", "press the button on the wall forward", "press in the button"],
}


def task_instructions(task: str) -> list[str]:
    """The language instructions of ``task``: its :data:`TASK_DESCRIPTIONS` followed by its
    :data:`EXTRA_INSTRUCTIONS` (6 for the tasks of the language experiments, 3 for the others)."""
    key = normalize_task(task)
    return list(TASK_DESCRIPTIONS[key]) + list(EXTRA_INSTRUCTIONS.get(key, []))


_SUFFIX = "-v3"


def normalize_task(name: str) -> str:
    """Canonical task name, without ``-v3``, blanks and case: ``normalize_task("reach-v3") ==
    normalize_task("Reach") == "reach"``. An unknown task raises ``ValueError`` listing every valid
    name (and "did you mean ..." where one is close)."""
    if not isinstance(name, str):
        raise ValueError(f"task name must be a string, got {type(name).__name__}: {name!r}")
    key = name.strip().lower()
    if key.endswith(_SUFFIX):
        key = key[: -len(_SUFFIX)]
    if key in TASK_DESCRIPTIONS:
        return key
    close = difflib.get_close_matches(key, ALL_TASKS, n=3, cutoff=0.6)
    hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(f"Unknown MetaWorld task {name!r}.{hint} Valid tasks (with or without '-v3'): "
                     + ", ".join(ALL_TASKS))


def metaworld_name(name: str) -> str:
    """MetaWorld's own name of a task: ``metaworld_name("reach") == "reach-v3"``."""
    return normalize_task(name) + _SUFFIX


# Workspace crop boxes (world frame, metres). MetaWorld's table top is the plane z = 0 (table: x in
# [-0.7, 0.7], y in [0.2, 1.0]); retaining walls 1 cm thick, 12 cm high, stand on its edges. The
# default box keeps the table top inside the walls and the space above it where the arm and the
# objects move; points at or below ``table_z`` (table top, floor) are removed.
#: The crop box of every task without an override: ``low``/``high`` corners and the table plane.
WORKSPACE_DEFAULT: dict[str, tuple[float, float, float] | float] = {
    "low": (-0.675, 0.225, -0.05),
    "high": (0.675, 0.975, 0.8),
    "table_z": 0.003,
}
#: Per-task overrides (merged over WORKSPACE_DEFAULT), for tasks whose fixtures reach past the default.
TASK_WORKSPACES: dict[str, dict] = {}


def workspace_for_task(task: str | None = None, **overrides) -> dict:
    """The crop box ``{low, high, table_z}`` of ``task`` (with or without ``-v3``; ``None``: the
    default box), with the ``overrides`` that are not None on top.

    Used by ``clar_rl.transforms.CropWorkspace`` and the pre-training builder alike, so both crop a
    task's clouds to the same box. An unknown task raises ``ValueError`` naming the valid ones.
    """
    box = dict(WORKSPACE_DEFAULT)
    if task is not None:
        box.update(TASK_WORKSPACES.get(normalize_task(task), {}))
    box.update({k: v for k, v in overrides.items() if v is not None})
    return box
