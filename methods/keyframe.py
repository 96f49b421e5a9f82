"""Keyframe heuristic: key states where the gripper toggles or the arm comes to rest.

The keyframe rule of the manipulation literature (PerAct, C2F-ARM, HDP): a keyframe is a state
where the gripper opens or closes, or where the arm stops after moving. Nothing is learned.

Events, as observation indices (actions[t] leads from obs t to obs t+1):

- gripper toggle: obs t where the gripper command (the last action dimension; its sign is
  open/close) changes sign from the last non-zero command before it, i.e. the state in which the
  new command is first issued (the convention of `awe_threshold`'s forced gripper waypoints);
- rest: obs t0 where a run of at least `min_rest` steps starts in which the arm's joint speed
  stays below `rest_threshold`, provided some earlier step was faster (the arm moved first; the
  still start of a demo is not a rest). Joint speed over step t is the Euclidean norm of
  qpos[t+1] - qpos[t] over the arm joints (radians per control step). Consecutive `qpos` (the
  realised motion) is used rather than the action magnitude (the commanded delta), because the
  converted pd_joint_delta_pos actions keep small tracking corrections while the arm is still;
- the end T, always.

The union, time-ordered and without repeats, is mapped onto `num_slots` fixed slots by
`bench.labelling.to_slots` (the last K survive, right-aligned, -1 in front), like `awe_threshold`.
Which columns are the arm's `qpos` comes from the task registry (`Task.view_slice("qpos", S)`
and `Task.arm_joints`), in the full or the learner observation alike.

Defaults, measured on the first 100 motion-planned demos of PickCube and StackCube (quick
profile's sets, learner view; script in the i16 closing note). The gripper command is exactly
+1 / -1 and toggles once per PickCube demo and twice per StackCube demo (grasp, release). Moving
arm speed has median 1.5e-2 rad/step; it dips to 5e-4..3e-3 for 1-4 steps where the planner
joins two segments, and stays below 3e-4 for 6-8 steps while the planner closes or opens the
gripper. With `rest_threshold=1e-3`, `min_rest=5` every demo gets exactly the gripper rests
(1.00 rests per PickCube demo, 2.00 per StackCube demo, all within 3 steps of a toggle); a
threshold of 3e-3 or `min_rest` 2-3 adds planner junctions (up to 4.1 rests per demo, half of
them more than 3 steps from any toggle), 3e-4 misses 19 % of StackCube's. So on these
planner-made demos the rests repeat the toggles a step later; on human or learned demos, with
pauses that are not gripper actions, they are the part that differs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import BenchError
from bench.labelling import Labeller, register, to_slots
from bench.search_space import int_range, log_range
from bench.types import Trajectory


def gripper_toggles(command: np.ndarray) -> np.ndarray:
    """Indices t >= 1 where sign(command[t]) differs from the last non-zero sign before t.

    Zero commands carry the previous sign forward (they neither open nor close), so a toggle
    through a zero is reported once, at the first command of the new sign.
    """
    s = np.sign(np.asarray(command, dtype=np.float64))  # (T,)
    if len(s) < 2:
        return np.zeros(0, dtype=np.int64)
    last = np.maximum.accumulate(np.where(s != 0, np.arange(len(s)), 0))
    held = np.where(s[last] != 0, s[last], 0.0)  # (T,) the sign in force at each step
    change = (held[1:] != held[:-1]) & (held[:-1] != 0) & (s[1:] != 0)
    return np.flatnonzero(change) + 1


def rest_starts(speed: np.ndarray, threshold: float, min_len: int) -> np.ndarray:
    """Starts t0 of runs of >= `min_len` steps with speed < `threshold` that follow a faster step.

    `speed[t]` is the arm's speed over step t (obs t -> t+1), so t0 is the observation at which
    the arm has arrived and stays: the first state of the rest.
    """
    slow = np.asarray(speed) < threshold  # (T,)
    if not slow.any():
        return np.zeros(0, dtype=np.int64)
    edges = np.diff(np.r_[0, slow.astype(np.int8), 0])
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    moved_before = starts > 0  # a run starting at 0 is the still start, not a rest after moving
    return starts[(stops - starts >= min_len) & moved_before].astype(np.int64)


def arm_speed(qpos_arm: np.ndarray) -> np.ndarray:
    """(T,) Euclidean norm of consecutive arm joint differences, radians per control step."""
    q = np.asarray(qpos_arm, dtype=np.float64)  # (T+1, J)
    return np.linalg.norm(np.diff(q, axis=0), axis=1)


@dataclass(frozen=True)
class KeyframeConfig:
    num_slots: int = 10
    """Trainer slots; with more events than slots the last `num_slots` are kept (see to_slots)."""
    rest_threshold: float = 1e-3
    """Arm speed (rad per control step, norm over the arm joints) below which the arm rests:
    between the gripper rests (< 3e-4) and the planner's segment junctions (module docstring)."""
    min_rest: int = 5
    """A rest lasts at least this many steps below `rest_threshold` (junctions last 1-4)."""
    gripper: bool = True
    """Gripper-command sign changes are keyframes."""
    rest: bool = True
    """Rests of the arm after moving are keyframes."""

    def __post_init__(self) -> None:
        if self.num_slots < 1:
            raise BenchError(f"keyframe: num_slots must be >= 1, got {self.num_slots}")
        if self.rest_threshold <= 0:
            raise BenchError(f"keyframe: rest_threshold must be > 0, got {self.rest_threshold}")
        if self.min_rest < 1:
            raise BenchError(f"keyframe: min_rest must be >= 1, got {self.min_rest}")


@register(
    "keyframe",
    description="Keyframe heuristic (PerAct/C2F-ARM): gripper toggles and arm rests, plus the end",
)
class Keyframe(Labeller):
    Config = KeyframeConfig
    search_space = {  # the rest speed threshold and the minimum rest length (K slots fixed)
        "rest_threshold": log_range(
            1e-4, 1e-2, "default 1e-3 rad/step: gripper rests < 3e-4, moving ~1.5e-2"
        ),
        "min_rest": int_range(1, 12, "default 5 steps: planner junctions last 1-4, rests 6-8"),
    }

    def events(self, traj: Trajectory) -> np.ndarray:
        """Every keyframe (variable count), time-ordered, distinct, ending at T."""
        found = [np.array([traj.num_obs - 1], dtype=np.int64)]
        if self.config.gripper:
            found.append(gripper_toggles(traj.actions[:, -1]))
        if self.config.rest:
            cols = self.task.view_slice("qpos", traj.obs.shape[1])
            arm = traj.obs[:, cols.start : cols.start + self.task.arm_joints]  # (T+1, J)
            speed = arm_speed(arm)
            found.append(rest_starts(speed, self.config.rest_threshold, self.config.min_rest))
        return np.unique(np.concatenate(found))

    def label(self, traj: Trajectory) -> np.ndarray:
        return to_slots(self.events(traj), self.num_slots)
