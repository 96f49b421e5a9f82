"""Task registry: every per-task fact of keystate-bench lives here and nowhere else.

A `Task` names the paper's task, the ManiSkill environment behind it, how demonstrations are
made, how long an evaluation episode runs, which environment seeds are "seen" and "unseen",
and how ground-truth key states are computed from simulator predicates.

Adding a task is one `register(Task(...))` call below (see CONTRIBUTING.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.profiles import PROFILES, Profile

# A predicate maps (unwrapped ManiSkill env, its `info` dict) to a bool array of shape (num_envs,).
Predicate = Callable[[Any, dict], Any]


# Ground-truth index conventions (Task.ground_truth_keys): which observation a key state is.
GT_CONVENTIONS = ("cotpc", "infocon")
DEFAULT_GT_CONVENTION = "cotpc"


@dataclass(frozen=True)
class KeyState:
    """One ground-truth key state: where a simulator predicate first holds.

    `flag` names a predicate recorded for every observation of a demonstration
    (`Trajectory.flags[flag][i]` is the predicate evaluated at observation i; index 0 is the reset).
    The key state is observation `first_true + offset` under the "cotpc" convention (ours, the
    default): offset 0 is "the obs after the first step the predicate holds" (CoTPC's), offset -1
    is "that step itself" (StackCube's "on B, released"). Under the "infocon" convention (the
    public InfoCon code's his.py) it is `first_true + infocon_offset`: one step earlier than
    CoTPC's for every key except StackCube's "released", which is the same step in both. The
    final observation is always appended as the "end" key state (the same in both conventions).
    """

    flag: str
    description: str
    offset: int = 0
    infocon_offset: int = -1

    def offset_for(self, convention: str) -> int:
        """The index offset from the predicate's first true observation under `convention`."""
        return self.infocon_offset if convention == "infocon" else self.offset


@dataclass(frozen=True)
class CameraView:
    """Where figures look from: ManiSkill's human render camera placed for one task.

    The camera sits at `eye` looking at `target` (world metres, ManiSkill's `look_at`) with a
    vertical field of view `fov` (radians). `crop` = (left, top, size), fractions of the rendered
    image, keeps a square around the workspace (objects and gripper); the renderer renders the
    full image at resolution / size so the kept square is the requested resolution.
    """

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float = 1.0
    crop: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        left, top, size = self.crop
        if not (0 < size <= 1 and 0 <= left and 0 <= top and max(left, top) + size <= 1 + 1e-9):
            raise ValueError(f"CameraView.crop {self.crop}: a (left, top, size) box inside [0, 1]")
        if not 0 < self.fov < 3.1:
            raise ValueError(f"CameraView.fov {self.fov}: radians in (0, pi)")


def check_gt_convention(convention: str) -> str:
    """`convention` if it is one of GT_CONVENTIONS; BenchError (one line, the valid ones) if not."""
    if convention not in GT_CONVENTIONS:
        raise BenchError(
            f"unknown ground-truth convention {convention!r}; valid: {', '.join(GT_CONVENTIONS)}"
        )
    return convention


@dataclass(frozen=True)
class Task:
    """One benchmark task.

    Description / Randomizations / Success conditions follow ManiSkill's own task docstrings.
    """

    name: str  # paper name, e.g. "StackCube"
    env_id: str  # ManiSkill id, e.g. "StackCube-v1"
    description: str
    horizon: int  # evaluation episode length (exactly this many steps; success_once over it)
    solver: str  # "module:function" of the demonstration solver (pd_joint_pos)
    solver_version: str  # bump when the solver or the conversion changes the demos
    predicates: dict[str, Predicate]  # flags recorded at every observation
    key_states: tuple[KeyState, ...]  # ground-truth key states (the end is implicit)
    control_mode: str = "pd_joint_delta_pos"
    obs_mode: str = "state"
    solver_control_mode: str = "pd_joint_pos"
    unseen_seed_start: int = 1_000_000  # unseen (test) seeds: [start, start + n)
    val_seed_start: int = 2_000_000  # validation seeds (sweeps tune on these): [start, start + n)
    max_demo_seed: int = 1_000_000  # demo (seen) seeds stay below
    max_eval_seeds: int = 1_000_000  # size of the unseen and val ranges
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    label: str = ""  # how the task is shown in reports (defaults to name)
    splits: tuple[str, ...] = ("seen", "unseen")  # evaluation splits, in report order
    # extra env kwargs per evaluation split (e.g. unseen object types); "seen" kwargs also make demos
    split_env_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    env_module: str = ""  # module to import so a custom env is registered (also in workers)
    llm_subgoals: tuple[
        str, ...
    ] = ()  # pinned LLM plan (reports/reference/paper.md §4) for llm_clip
    # The flat `state` observation, in ManiSkill's order: (name, size) per entry. Optional: when
    # omitted it is read from the simulator the first time it is needed (`layout`); declared, it
    # works without a simulator and tests/test_tasks_sim.py checks it against ManiSkill's.
    obs_layout: tuple[tuple[str, int], ...] = ()
    # Entries of the layout that the paper's (ManiSkill2) observation did not have and that
    # leak ground truth (e.g. PickCube-v1's `is_grasped` flag, a key-state predicate itself).
    # Dropped for labellers and policies unless a run asks for them (`--privileged-obs`).
    privileged_obs: tuple[str, ...] = ()
    # The first `arm_joints` entries of "qpos" / "qvel" are the arm's joints, the rest the gripper's
    # fingers (Panda: 7 + 2); the last action dimension is the gripper command (sign: open/close).
    arm_joints: int = 7
    # DART-style noise injection into the demonstrations (a demo-recipe option, off = the
    # paper's demos; `for_profile` sets it, see bench.demos.run_seed): std of Gaussian noise
    # added to the executed arm action while converting, the recorded label staying the
    # planner's corrective action. Part of `demo_version`, so noisy sets are separate files.
    demo_noise: float = 0.0
    # This task's demo noise per profile name where its planner needs another level than the
    # profile's own (`Profile.demo_noise`), chosen from a measured success-of-attempts curve
    # (scripts/demo_noise_curve.py); 0.0 makes clean demos under that profile.
    profile_demo_noise: dict[str, float] = field(default_factory=dict)
    # The key-state frame strips' camera (reports): ManiSkill's human render camera at this pose,
    # cropped to the workspace; None keeps the env's own render-camera pose, uncropped.
    figure_view: CameraView | None = None

    @property
    def display_name(self) -> str:
        return self.label or self.name

    @property
    def demo_version(self) -> str:
        """Solver version plus the demo recipe: what names and tells apart this task's demo sets."""
        return self.solver_version + recipe_suffix(self.demo_noise)

    def with_demo_noise(self, std: float) -> Task:
        """This task with demonstrations made under DART-style action noise `std` (0 = none)."""
        if std < 0:
            raise BenchError(f"demo_noise must be >= 0, got {std}")
        return dataclasses.replace(self, demo_noise=float(std))

    def for_profile(self, profile: Profile) -> Task:
        """This task with the demo recipe of `profile`: its `profile_demo_noise` entry for the
        profile where it has one, else the profile's `demo_noise`."""
        return self.with_demo_noise(self.profile_demo_noise.get(profile.name, profile.demo_noise))

    def flags(self, env: Any, info: dict) -> dict[str, bool]:
        """Every predicate of one environment after a step: `env` the unwrapped ManiSkill env
        (one sub-env), `info` its step info, batched tensors or (CPUGymWrapper) unbatched numpy.
        What demos record per observation (bench.demos) and evaluation per step (bench.evaluate)."""
        out = {}
        for k, p in self.predicates.items():
            v = p(env, info)
            out[k] = bool(np.asarray(v.cpu() if hasattr(v, "cpu") else v).reshape(-1)[0])
        return out

    @property
    def num_key_states(self) -> int:
        """Ground-truth key states including the end."""
        return len(self.key_states) + 1

    @property
    def layout(self) -> tuple[tuple[str, int], ...]:
        """The flat state observation's (name, size) entries: `obs_layout` where the entry
        declares it, else read from the simulator once per process (bench.sim.read_obs_layout)."""
        if self.obs_layout:
            return self.obs_layout
        key = repr((self.env_id, self.env_module, self.obs_mode, self.control_mode))
        key += repr((self.env_kwargs, self.split_env_kwargs.get("seen", {})))
        if key not in _READ_LAYOUTS:
            from bench.sim import read_obs_layout

            layout = read_obs_layout(self)
            absent = sorted(set(self.privileged_obs) - {n for n, _ in layout})
            if absent:
                raise BenchError(
                    f"task {self.name}: privileged_obs {absent} are not entries of its observation "
                    f"({', '.join(n for n, _ in layout)})"
                )
            _READ_LAYOUTS[key] = layout
        return _READ_LAYOUTS[key]

    @property
    def obs_dim(self) -> int:
        return sum(n for _, n in self.layout)

    def obs_slice(self, name: str) -> slice:
        """Columns of observation entry `name` (e.g. "qpos") in the flat state observation."""
        start = 0
        for key, n in self.layout:
            if key == name:
                return slice(start, start + n)
            start += n
        raise KeyError(f"task {self.name}: no observation entry {name!r}")

    def obs_index(self, privileged: bool = False) -> np.ndarray:
        """Observation columns that labellers and policies see: all, or all but privileged ones."""
        keep = np.ones(self.obs_dim, dtype=bool)
        if not privileged:
            for name in self.privileged_obs:
                keep[self.obs_slice(name)] = False
        return np.flatnonzero(keep)

    def view_slice(self, name: str, width: int) -> slice:
        """Columns of entry `name` in an observation `width` columns wide, as a labeller gets it.

        `width` tells the two views apart: the full layout (`obs_dim`, `--privileged-obs`) or the
        learner view without the privileged entries (`obs_index()`), where every column after a
        dropped entry moves left. Raises BenchError for another width or a dropped entry.
        """
        full = self.obs_slice(name)
        if width == self.obs_dim:
            return full
        index = self.obs_index()
        if width != len(index):
            raise BenchError(
                f"task {self.name}: an observation of {width} columns is neither the full layout "
                f"({self.obs_dim}) nor the learner view ({len(index)})"
            )
        if name in self.privileged_obs:
            raise BenchError(f"task {self.name}: {name!r} is privileged, not in the learner view")
        start = int(np.searchsorted(index, full.start))
        return slice(start, start + full.stop - full.start)

    def seed_range(self, split: str) -> range:
        """Where a split's seeds are drawn from: demos (seen), unseen (test) or val."""
        if split == "seen":
            return range(self.max_demo_seed)
        start = self.val_seed_start if split == "val" else self.unseen_seed_start
        return range(start, start + self.max_eval_seeds)

    def unseen_seeds(self, n: int) -> list[int]:
        """The first n unseen seeds, unfiltered (bench.demos.eval_seed_list filters them)."""
        return list(self.seed_range("unseen")[:n])

    def ground_truth_keys(
        self, flags: dict[str, np.ndarray], gt_convention: str = DEFAULT_GT_CONVENTION
    ) -> np.ndarray:
        """Ground-truth key-state observation indices, time-ordered, -1 where a predicate never holds.

        `flags[name]` has shape (T+1,), one value per observation. The last entry is the end (T).
        `gt_convention`: "cotpc" (default) or "infocon", see KeyState; indices are clipped to
        [0, T].
        """
        check_gt_convention(gt_convention)
        n_obs = len(next(iter(flags.values())))
        keys = []
        for ks in self.key_states:
            f = np.asarray(flags[ks.flag], dtype=bool)
            hit = np.flatnonzero(f)
            off = ks.offset_for(gt_convention)
            keys.append(int(np.clip(hit[0] + off, 0, n_obs - 1)) if len(hit) else -1)
        keys.append(n_obs - 1)
        return np.asarray(keys, dtype=np.int64)


def recipe_suffix(demo_noise: float) -> str:
    """How a demo recipe names its sets and manifests: "" for the paper's clean demos, else
    "-dart<std>" (Task.demo_version, bench.manifest.Manifest.name)."""
    return f"-dart{demo_noise:g}" if demo_noise else ""


_REGISTRY: dict[str, Task] = {}
_READ_LAYOUTS: dict[str, tuple[tuple[str, int], ...]] = {}  # Task.layout's, read from the sim


def register(task: Task) -> Task:
    for key in (task.name.lower(), task.env_id.lower()):
        if key in _REGISTRY and _REGISTRY[key] is not task:
            raise ValueError(f"task {key!r} is registered twice")
    for ks in task.key_states:
        if ks.flag not in task.predicates:
            raise ValueError(f"task {task.name}: key state flag {ks.flag!r} has no predicate")
    names = [n for n, _ in task.obs_layout]  # a layout read from the simulator is checked there
    if names and (len(set(names)) != len(names) or not set(task.privileged_obs) <= set(names)):
        raise ValueError(f"task {task.name}: obs_layout repeats a name or lacks a privileged entry")
    unknown = sorted(set(task.profile_demo_noise) - set(PROFILES))
    if unknown or any(v < 0 for v in task.profile_demo_noise.values()):
        raise ValueError(
            f"task {task.name}: profile_demo_noise needs profile names ({', '.join(PROFILES)}) "
            f"and levels >= 0, got {task.profile_demo_noise}"
        )
    ranges = {s: task.seed_range(s) for s in ("seen", "unseen", "val")}
    for a, b in (("seen", "unseen"), ("seen", "val"), ("unseen", "val")):
        ra, rb = ranges[a], ranges[b]
        if ra.start < rb.stop and rb.start < ra.stop:
            raise ValueError(f"task {task.name}: {b} seeds overlap the {a} seed range")
    _REGISTRY[task.name.lower()] = task
    _REGISTRY[task.env_id.lower()] = task
    return task


def all_tasks() -> list[Task]:
    seen: dict[str, Task] = {}
    for t in _REGISTRY.values():
        seen.setdefault(t.name, t)
    return list(seen.values())


def get_task(name: str) -> Task:
    """Look a task up by paper name or ManiSkill id, case-insensitively."""
    try:
        return _REGISTRY[name.lower()]
    except KeyError:
        if name.lower() == "turnfaucet-v1":
            raise BenchError(
                "TurnFaucet-v1 (ManiSkill's PartNet-Mobility faucets) is not supported yet: its "
                "assets cannot be downloaded here and the scripted solver targets procedural "
                "faucets; use --task TurnFaucet (procedural faucets)"
            ) from None
        choices = ", ".join(t.name for t in all_tasks())
        raise BenchError(f"unknown task {name!r}; valid tasks: {choices}") from None


# ---------------------------------------------------------------------------------------------
# Predicates (batched: each returns a bool tensor of shape (num_envs,))


def _info(key: str) -> Predicate:
    return lambda env, info: info[key]


def _stack_on_b_released(env: Any, info: dict) -> Any:
    return info["is_cubeA_on_cubeB"] & ~info["is_cubeA_grasped"]


def _peg_grasped(env: Any, info: dict) -> Any:
    return env.agent.is_grasping(env.peg)


def _peg_aligned(env: Any, info: dict, tol: float = 0.01) -> Any:
    """Peg grasped, and its head and centre both within `tol` m of the hole axis (hole frame x)."""
    hole_inv = env.box_hole_pose.inv()
    head = (hole_inv * env.peg_head_pose).p  # (N, 3)
    centre = (hole_inv * env.peg.pose).p  # (N, 3)
    near = lambda p: (p[:, 1].abs() <= tol) & (p[:, 2].abs() <= tol)  # noqa: E731
    return near(head) & near(centre) & env.agent.is_grasping(env.peg)


_MP = "mani_skill.examples.motionplanning.panda.solutions"
_PANDA = (("qpos", 9), ("qvel", 9))  # agent proprioception: 7 arm joints + 2 finger joints

register(
    Task(
        name="PickCube",
        env_id="PickCube-v1",
        description="Pick up a cube and move it to a goal position (key states: grasped, end).",
        horizon=150,
        solver=f"{_MP}.pick_cube:solve",
        solver_version="ms3.0.1-mp-2",
        predicates={"is_grasped": _info("is_grasped")},
        key_states=(KeyState("is_grasped", "cube grasped"),),
        llm_subgoals=("The robot is grasping the red cube",),
        obs_layout=_PANDA
        + (
            ("is_grasped", 1),
            ("tcp_pose", 7),
            ("goal_pos", 3),
            ("obj_pose", 7),
            ("tcp_to_obj_pos", 3),
            ("obj_to_goal_pos", 3),
        ),
        privileged_obs=("is_grasped",),  # ManiSkill2's PickCube-v0 has no grasp flag
        # cube, gripper and the (shown) goal marker up to its 0.3 m height; checked on demos 0-1
        figure_view=CameraView(
            eye=(0.45, 0.5, 0.45), target=(0.0, 0.0, 0.12), crop=(0.15, 0.0, 0.8)
        ),
    )
)
register(
    Task(
        name="StackCube",
        env_id="StackCube-v1",
        description="Pick cube A and stack it on cube B (key states: A grasped, A on B released, end).",
        horizon=200,
        solver=f"{_MP}.stack_cube:solve",
        solver_version="ms3.0.1-mp-2",
        predicates={
            "is_cubeA_grasped": _info("is_cubeA_grasped"),
            "is_cubeA_on_cubeB_released": _stack_on_b_released,
        },
        key_states=(
            KeyState("is_cubeA_grasped", "cube A grasped"),
            # "released" takes the step itself in CoTPC's and in InfoCon's his.py alike
            KeyState(
                "is_cubeA_on_cubeB_released", "A on B and released", offset=-1, infocon_offset=-1
            ),
        ),
        llm_subgoals=(
            "The robot has just grasped the red cube.",
            "The red cube is on top of the green cube.",
        ),
        obs_layout=_PANDA
        + (
            ("tcp_pose", 7),
            ("cubeA_pose", 7),
            ("cubeB_pose", 7),
            ("tcp_to_cubeA_pos", 3),
            ("tcp_to_cubeB_pos", 3),
            ("cubeA_to_cubeB_pos", 3),
        ),
        # both cubes (spawned within 0.1 m of the origin) and the gripper; checked on demos 0-1
        figure_view=CameraView(
            eye=(0.35, 0.4, 0.35), target=(0.0, 0.0, 0.1), crop=(0.15, 0.0, 0.8)
        ),
    )
)
register(
    Task(
        name="PegInsertion",
        env_id="PegInsertionSide-v1",
        description="Grasp a peg and insert it sideways into a hole (key states: grasped, aligned, end).",
        horizon=200,
        solver=f"{_MP}.peg_insertion_side:solve",
        solver_version="ms3.0.1-mp-2",
        predicates={"is_peg_grasped": _peg_grasped, "is_peg_aligned": _peg_aligned},
        key_states=(
            KeyState("is_peg_grasped", "peg grasped"),
            KeyState("is_peg_aligned", "peg aligned with the hole (head and centre within 1 cm)"),
        ),
        llm_subgoals=("The robot is grasping the peg", "The peg is aligned with the hole"),
        obs_layout=_PANDA
        + (
            ("tcp_pose", 7),
            ("peg_pose", 7),
            ("peg_half_size", 3),
            ("box_hole_pose", 7),
            ("box_hole_radius", 1),
        ),
        # cpu: clean demos. Success of demo attempts (scripts/demo_noise_curve.py --task
        # PegInsertion, seeds 0-5 planned once and converted at each level, 2437 s on a shared
        # 2-core CPU at nice 15): noise 0 kept 2/6, 0.02 1/6, 0.05 0/6, 0.1 0/6 (4 plans failed
        # at every level; of the 2 planned seeds 2, 1, 0, 0 converted). Issue 27 at 0.1: 23 of
        # 83 attempts kept; clean: 100 of 134 in 678 s. Noise breaks the insertion: clean until
        # a longer curve shows a level that keeps most planned seeds. The cpu set (`bench demos
        # --task PegInsertion --num 100 --workers 2`, 2026-12-24, beside one 1-thread job): 100
        # of 134 attempts kept in 196 s; pinned in reports/reference/demos/PegInsertion-n100.json.
        # Noise in one phase only (scripts/phase_demos.py --noise 0.1, 120 demos, 2 workers,
        # 2026-12-24): until the peg is grasped 120 of 398 attempts kept (30 %, 450 s), until
        # the plan's first gripper command (the approach only) 120 of 368 (33 %, 457 s): the
        # noise breaks the insertion even when it stops before the fingers close. A closed-loop
        # expert (the solver run in the noisy episode, scripts/demo_noise_curve.py --also, seeds
        # 10-49, paired): noise 0.1 until aligned keeps 25/40, the replayed plan 16/40, clean
        # 31/40; 120 such demos: 120 of 191 attempts (phase_demos.py --closed-loop, 1 worker,
        # 648 s). Its cpu policy aligns more (70 / 22 % seen / unseen, recipe 42 / 6) but
        # inserts 6 / 0 %; closed loop with noise 0.05 throughout (25/40 kept, corrective
        # labels in the insertion too) 4 / 0 % (reports/policy_diagnosis.md): the recipe stays
        # clean.
        profile_demo_noise={"cpu": 0.0},
    )
)


def _handle_contacted(env: Any, info: dict) -> Any:
    """Either finger presses on the faucet handle (pairwise contact force >= 0.5 N)."""
    return env.is_handle_contacted()


register(
    Task(
        name="TurnFaucet",
        env_id="TurnFaucetProc-v1",
        description=(
            "Turn a procedurally built faucet handle past its target angle "
            "(offline stand-in for PartNet-Mobility faucets; key states: handle contacted, end)."
        ),
        horizon=250,
        solver="bench.solvers.turn_faucet:solve",
        solver_version="proc-faucet-2",
        predicates={"is_handle_contacted": _handle_contacted},
        key_states=(KeyState("is_handle_contacted", "a finger is in contact with the handle"),),
        label="TurnFaucet (procedural faucets)",
        splits=("seen", "unseen", "unseen_faucet"),
        split_env_kwargs={
            "seen": {"faucet_types": "seen"},
            "unseen": {"faucet_types": "seen"},
            "unseen_faucet": {"faucet_types": "unseen"},
        },
        env_module="bench.envs.turn_faucet_proc",
        llm_subgoals=("The robot is in contact with the faucet.",),
        obs_layout=_PANDA
        + (
            ("tcp_pose", 7),
            ("target_angle_diff", 1),
            ("target_joint_axis", 3),
            ("target_link_pos", 3),
            ("handle_link_pos", 3),
            ("angle_dist", 1),
        ),
        # cpu: the profile's demo noise (0.1). Success of demo attempts (scripts/
        # demo_noise_curve.py --task TurnFaucet, seeds 0-3 planned once and converted at each
        # level, 1011 s on a shared 2-core CPU at nice 15): 4/4 kept at 0, 0.02, 0.05 and 0.1.
        # The cpu set (bench reproduce --table 1 --profile cpu --tasks TurnFaucet, 2026-12-18):
        # 100 of 100 attempts kept in 100 s beside a cpu cell; pinned in reports/reference/demos.
    )
)
