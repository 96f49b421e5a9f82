"""Scripted solver for TurnFaucetProc-v1: push the handle along its arc with closed fingers.

Same signature and return convention as ManiSkill's motion-planning solutions
(`mani_skill/examples/motionplanning/panda/solutions/pick_cube.py`): reset with `seed`, step the
env in `pd_joint_pos` through `PandaArmMotionPlanningSolver`, return the last step's
`(obs, reward, terminated, truncated, info)` or -1 when planning fails.

The handle link's frame has columns (joint axis, handle direction, push tangent) (see
bench/envs/turn_faucet_proc.py), so the arc is known from the handle pose alone:
    contact(θ) = o + r (cos θ d + sin θ t),    tangent(θ) = -sin θ d + cos θ t.
The gripper stays top-down. On a vertical axis it goes down beside the lever and pushes with the
outer face of one finger (closing direction = tangent); on a horizontal axis it comes from above
and presses the lever down with its fingertips (closing direction = the joint axis).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import sapien
from mani_skill.examples.motionplanning.panda.motionplanner import PandaArmMotionPlanningSolver

FINGER_SIDE = 0.016  # tcp to the closed fingers' outer face, along the closing direction (m)
FINGER_TIP = 0.011  # tcp to the fingertips' bottom face, along the approach direction (m)
CLEARANCE = 0.015  # gap left before the push starts (m)
PRE_HEIGHT = 0.07  # the approach pose is this far above the push start (m)
OVERTURN = 0.15  # push this far past the target angle (rad); joint limits sit further out
ARC_STEP = 0.12  # rad between arc waypoints
PUSH_STEP = 0.03  # rad per joint per control step while pushing (0.6 rad/s at 20 Hz)
TURN_SPEED = 0.6  # rad/s of the handle while pushing (joint damping resists speed)
PRESS = 0.004  # the push path runs this far inside the handle surface (arm compliance)
SETTLE_STEPS = 8  # hold the last push command so the PD controller catches up


def _closing_near(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Unit `v` with the sign that keeps the gripper closest to its reference yaw (it is symmetric)."""
    v = v / np.linalg.norm(v)
    return v if v @ ref >= 0 else -v


def _arc_poses(
    u: Any, angles: np.ndarray, gap: float, closing_ref: np.ndarray
) -> list[sapien.Pose]:
    """TCP poses pushing the handle at each joint angle in `angles`, `gap` metres short of contact."""
    p = u.faucet_params[0]
    T = u.handle_link.pose.to_transformation_matrix()[0].cpu().numpy()
    q0 = float(u.current_angle[0])
    o, a = T[:3, 3], T[:3, 0]
    # directions at joint angle 0 (undo the current angle)
    c0, s0 = np.cos(q0), np.sin(q0)
    d = c0 * T[:3, 1] - s0 * T[:3, 2]
    t = s0 * T[:3, 1] + c0 * T[:3, 2]
    vertical_axis = abs(a[2]) > 0.5
    down = np.array([0.0, 0.0, -1.0])
    poses, ref = [], closing_ref
    for th in angles:
        radial = np.cos(th) * d + np.sin(th) * t
        tangent = -np.sin(th) * d + np.cos(th) * t
        contact = o + p.contact_radius * radial
        if vertical_axis:
            tangent_h = tangent - tangent[2] * np.array([0, 0, 1.0])
            tangent_h /= np.linalg.norm(tangent_h)
            centre = contact - tangent_h * (p.half_tangent + FINGER_SIDE + gap)
            ref = closing = _closing_near(tangent_h, ref)
        else:
            surface = contact - tangent * p.half_tangent
            centre = surface + np.array([0, 0, FINGER_TIP + gap])
            closing = _closing_near(a - a[2] * np.array([0, 0, 1.0]), ref)
        poses.append(u.agent.build_grasp_pose(down, closing, centre))
    return poses


def _plan_through(
    planner: PandaArmMotionPlanningSolver,
    poses: list[sapien.Pose],
    max_step: float,
    min_steps: int = 1,
) -> dict | None:
    """Chain screw motions through `poses` into one joint path followed at constant speed."""
    mp = planner.planner
    dt = planner.base_env.control_timestep
    q = planner.robot.get_qpos()[0].cpu().numpy()
    n_arm = len(mp.joint_vel_limits)
    pieces = [q[None, :n_arm]]
    for pose in poses:
        res = mp.plan_screw(np.concatenate([pose.p, pose.q]), q, time_step=dt)
        if res["status"] != "Success":
            return None
        if len(res["position"]):
            pieces.append(res["position"])
            q = np.concatenate([res["position"][-1], q[n_arm:]])
    path = np.concatenate(pieces)  # (n, 7) joint positions along the chained screws
    # resample at constant joint-space speed: at most `max_step` rad per joint per control step
    seg = np.abs(np.diff(path, axis=0)).max(axis=1)  # (n-1,)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / max_step)), min_steps)
    grid = np.linspace(0.0, s[-1], n + 1)[1:]
    pos = np.stack([np.interp(grid, s, path[:, j]) for j in range(path.shape[1])], axis=1)
    return {"position": pos}


def solve(env: Any, seed: int | None = None, debug: bool = False, vis: bool = False) -> Any:
    env.reset(seed=seed)
    planner = PandaArmMotionPlanningSolver(
        env,
        debug=debug,
        vis=vis,
        base_pose=env.unwrapped.agent.robot.pose,
        visualize_target_grasp_pose=vis,
        print_env_info=False,
    )
    u = env.unwrapped
    p = u.faucet_params[0]
    ref = u.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()

    planner.close_gripper()
    start = _arc_poses(u, np.array([0.0]), CLEARANCE, ref)[0]
    above = sapien.Pose(start.p + np.array([0, 0, PRE_HEIGHT]), start.q)
    # approach: above the push start, then down to it
    res = planner.move_to_pose_with_screw(above)
    if res == -1:
        res = planner.move_to_pose_with_RRTConnect(above)
    if res == -1:
        planner.close()
        return -1
    res = planner.move_to_pose_with_screw(start)
    if res == -1:
        planner.close()
        return -1
    # push along the arc
    end = p.target_angle + OVERTURN
    angles = np.linspace(0.0, end, int(np.ceil(end / ARC_STEP)) + 1)
    poses = _arc_poses(u, angles, -PRESS, start.to_transformation_matrix()[:3, 1])
    min_steps = int(np.ceil(end / (TURN_SPEED * u.control_timestep)))
    path = _plan_through(planner, poses, PUSH_STEP, min_steps)
    if path is None:
        planner.close()
        return -1
    res = planner.follow_path(path, refine_steps=SETTLE_STEPS)
    planner.close()
    return res


def _main() -> None:
    """Success rate of the solver on one split: `python -m bench.solvers.turn_faucet --split seen -n 50`."""
    import argparse
    import time

    from bench.sim import make_env
    from bench.tasks import get_task

    ap = argparse.ArgumentParser(description=_main.__doc__)
    ap.add_argument(
        "--split",
        default="seen",
        help="seen (seeds 0..n-1) | unseen | unseen_faucet (unseen seeds)",
    )
    ap.add_argument("-n", type=int, default=50)
    args = ap.parse_args()
    task = get_task("TurnFaucet")
    seeds = list(range(args.n)) if args.split == "seen" else task.unseen_seeds(args.n)
    env = make_env(
        task, control_mode=task.solver_control_mode, split=args.split, max_episode_steps=1000
    )
    ok = 0
    steps, t0 = [], time.perf_counter()
    for seed in seeds:
        res = solve(env, seed=seed)
        u = env.unwrapped
        if res == -1:
            print(f"seed {seed} {u.faucet_params[0].model_id}: planning failed")
            continue
        ok += bool(res[-1]["success"][0])
        steps.append(int(u.elapsed_steps[0]))
    dt = time.perf_counter() - t0
    print(
        f"split={args.split} success {ok}/{len(seeds)} = {ok / len(seeds):.0%}; "
        f"episode steps mean {np.mean(steps):.0f} max {max(steps)}; {dt / len(seeds):.2f} s per demo"
    )
    env.close()


if __name__ == "__main__":
    _main()
