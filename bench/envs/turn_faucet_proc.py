"""TurnFaucetProc-v1: TurnFaucet with procedurally generated faucets (no PartNet-Mobility assets).

ManiSkill's `TurnFaucet-v1` needs PartNet-Mobility faucet meshes that cannot be downloaded
offline. This env keeps its task — turn a faucet handle on a revolute joint past a target angle —
and its observation, but builds each faucet from parameters with ManiSkill's articulation builder
(the way `build_robel_valve` builds RotateValve's valves): a fixed base (escutcheon, column, spout)
and one handle link on a revolute joint.

Faucet models
    `FAUCET_MODELS` is a fixed pool of `NUM_SEEN + NUM_UNSEEN` models drawn from
    `np.random.RandomState(FAUCET_SEED)`: handle shape ("bar", "round", "paddle", "ball", "tee",
    "cross"), joint placement ("top": vertical axis on top of the column, the lever swings
    sideways; "front"/"side": horizontal axis on the column's front/side face, the lever is
    pushed down), handle length and thickness, column size, joint friction and damping, and the
    required turn angle. The first `NUM_SEEN` models are the *seen* types (demos, seen and
    unseen-seed evaluation), the rest the *unseen* types (the paper's "unseen faucet" split).
    `faucet_types` ("seen", "unseen", "all" or a list of model ids) selects the pool per env.

Randomizations (per reset, from the episode seed)
    - the faucet model, uniformly from the selected pool (the scene is rebuilt on each reset
      when num_envs == 1, as TurnFaucet-v1 does)
    - the faucet's xy position (+-3 cm / +-5 cm) and yaw (+-15 degrees)
    - the robot's initial joint positions (noise 0.02, TableSceneBuilder)

Success
    the handle's joint angle reaches the model's target angle (`angle_dist < 0`).

Observation extras (as TurnFaucet-v1, plus the handle link's current position)
    tcp_pose, target_angle_diff, target_joint_axis, target_link_pos, handle_link_pos,
    and in state modes angle_dist.

Geometry convention: a SAPIEN revolute joint turns about its frame's x axis. The handle link's
frame *is* the joint frame (pose_in_child = identity), with columns (axis, handle direction,
tangent): a positive turn moves the handle from its direction towards its tangent, so the
handle link pose alone tells a solver where the lever points and which way it must be pushed.
Inertials are left to SAPIEN (computed from the collision shapes) and handle gravity is off:
a real cartridge holds the lever where it is left; here joint friction/damping do the rest.

Each reset with num_envs == 1 rebuilds the scene (~0.45 s on a 2-core CPU, as TurnFaucet-v1);
stepping costs about what PickCube-v1's does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import sapien
import sapien.physx as physx
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table.scene_builder import TableSceneBuilder
from mani_skill.utils.structs.articulation import Articulation
from mani_skill.utils.structs.link import Link
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig
from transforms3d.euler import euler2quat
from transforms3d.quaternions import mat2quat

FAUCET_SEED = 20240  # fixes the model pool for everyone
NUM_SEEN = 16
NUM_UNSEEN = 8
SHAPES = ("bar", "round", "paddle", "ball", "tee", "cross")
PLACEMENTS = ("top", "front", "side")
FAUCET_X = 0.08  # faucet base centre, m in front of the table origin (robot base at x=-0.615)
MAX_HANDLE_Z = 0.14  # keeps every handle below the gripper's rest pose (fingertips ~0.17 m)
MIN_CONTACT_Z = 0.05  # lowest point the pushing fingertips may reach (above the table)
CONTACT_FORCE = 0.5  # N, finger-handle contact threshold of `is_handle_contacted`


@dataclass(frozen=True)
class FaucetParams:
    """One faucet model. Lengths in m, angles in rad; frames as in the module docstring."""

    model_id: str
    shape: str  # handle shape, one of SHAPES
    placement: str  # joint placement, one of PLACEMENTS
    column_radius: float
    column_height: float
    joint_height: float  # joint origin height above the table
    handle_length: float  # axis to handle tip
    half_axial: float  # handle half-extent along the joint axis
    half_tangent: float  # handle half-extent along the push direction (the pushed surface)
    tip_radius: float  # knob ("ball") / crossbar ("tee") half size; 0 otherwise
    hub_radius: float
    init_heading: float  # "top": handle yaw in the faucet frame; else its elevation
    turn_sign: int  # "top": +1 turns counter-clockwise seen from above; "side": which face
    friction: float
    damping: float
    target_angle: float  # required turn from the rest angle 0
    joint_limit: float  # upper joint limit (> target_angle)

    @property
    def contact_radius(self) -> float:
        """Where along the handle (from the axis) a solver should push."""
        return 0.6 * self.handle_length

    def joint_frame(self) -> np.ndarray:
        """(4, 4) joint frame in the faucet base frame: columns axis, handle direction, tangent."""
        c, s = np.cos(self.init_heading), np.sin(self.init_heading)
        R = self.column_radius
        if self.placement == "top":
            d = np.array([c, s, 0.0])
            a = np.array([0.0, 0.0, float(self.turn_sign)])
            o = np.array([0.0, 0.0, self.joint_height])
        elif self.placement == "front":
            d = np.array([-c, 0.0, s])
            a = np.array([0.0, -1.0, 0.0])
            o = np.array([-(R + self.hub_radius), 0.0, self.joint_height])
        else:  # side
            side = float(self.turn_sign)
            d = np.array([0.0, side * c, s])
            a = np.array([-side, 0.0, 0.0])
            o = np.array([0.0, side * (R + self.hub_radius), self.joint_height])
        T = np.eye(4)
        T[:3, :3] = np.stack([a, d, np.cross(a, d)], axis=1)
        T[:3, 3] = o
        return T

    def handle_points(self, angle: float) -> np.ndarray:
        """(2, 3) contact point and tip in the faucet base frame at joint angle `angle`."""
        T = self.joint_frame()
        d, t = T[:3, 1], T[:3, 2]
        u = np.cos(angle) * d + np.sin(angle) * t
        return T[:3, 3] + np.outer([self.contact_radius, self.handle_length], u)


def _sample_model(
    rng: np.random.RandomState, model_id: str, shape: str, placement: str
) -> FaucetParams:
    """Draw continuous parameters (redrawing the rare misfits) so the handle fits the workspace."""
    while True:
        L = rng.uniform(0.09, 0.14) if placement == "top" else rng.uniform(0.08, 0.13)
        wide = shape == "paddle"
        half_axial = rng.uniform(0.018, 0.026) if wide else rng.uniform(0.007, 0.011)
        half_tangent = rng.uniform(0.005, 0.007) if wide else rng.uniform(0.006, 0.009)
        if shape in ("round", "ball"):
            half_axial = half_tangent  # a capsule: one radius
        tip = {"ball": rng.uniform(0.015, 0.019), "tee": rng.uniform(0.022, 0.032)}.get(shape, 0.0)
        R = rng.uniform(0.022, 0.034)
        if placement == "top":
            joint_h = rng.uniform(0.07, 0.11)
            heading = np.pi + rng.choice([-1, 1]) * rng.uniform(np.deg2rad(25), np.deg2rad(45))
            sign = 1 if heading < np.pi else -1  # sweep across the front, towards the other side
            target = rng.uniform(1.0, 1.5)
            column_h = joint_h - half_axial - 0.004
            hub = max(0.7 * R, 0.018)
        else:
            heading = rng.uniform(np.deg2rad(10), np.deg2rad(35))
            sign = int(rng.choice([-1, 1]))
            target = rng.uniform(0.7, 1.05)
            # joint heights that keep the lever below MAX_HANDLE_Z at rest and the pushed
            # contact above MIN_CONTACT_Z (and the tip above the table) past the target
            low = np.sin(heading - target - 0.15)
            lo = max(0.08, MIN_CONTACT_Z - 0.6 * L * low, 0.03 - L * low)
            hi = min(0.125, MAX_HANDLE_Z - L * np.sin(heading) - half_tangent - tip)
            if lo > hi:
                continue
            joint_h = rng.uniform(lo, hi)
            column_h = joint_h + rng.uniform(0.02, 0.04)
            hub = rng.uniform(0.012, 0.016)
        p = FaucetParams(
            model_id=model_id,
            shape=shape,
            placement=placement,
            column_radius=float(R),
            column_height=float(column_h),
            joint_height=float(joint_h),
            handle_length=float(L),
            half_axial=float(half_axial),
            half_tangent=float(half_tangent),
            tip_radius=float(tip),
            hub_radius=float(hub),
            init_heading=float(heading),
            turn_sign=int(sign),
            friction=float(rng.uniform(0.02, 0.15)),
            damping=float(rng.uniform(0.2, 1.2)),
            target_angle=float(target),
            joint_limit=float(target + 0.4),
        )
        start, end = p.handle_points(0.0), p.handle_points(p.target_angle + 0.15)
        top_z = max(start[:, 2].max(), end[:, 2].max()) + max(p.half_tangent, p.half_axial, tip)
        if top_z <= MAX_HANDLE_Z and end[0, 2] >= MIN_CONTACT_Z and end[1, 2] >= 0.03:
            return p


def make_faucet_models(
    seed: int = FAUCET_SEED, num_seen: int = NUM_SEEN, num_unseen: int = NUM_UNSEEN
) -> tuple[FaucetParams, ...]:
    """The model pool: every (shape, placement) family in turn, continuous parameters random.

    "cross" (four spokes) only exists on a vertical axis; seen models come first.
    """
    rng = np.random.RandomState(seed)
    families = [(s, p) for s in SHAPES for p in PLACEMENTS if s != "cross" or p == "top"]
    order = [families[i] for i in rng.permutation(len(families))]
    models = []
    for i in range(num_seen + num_unseen):
        shape, placement = order[i % len(order)]
        models.append(_sample_model(rng, f"proc-{i:03d}", shape, placement))
    return tuple(models)


FAUCET_MODELS: tuple[FaucetParams, ...] = make_faucet_models()
SEEN_MODEL_IDS: tuple[str, ...] = tuple(m.model_id for m in FAUCET_MODELS[:NUM_SEEN])
UNSEEN_MODEL_IDS: tuple[str, ...] = tuple(m.model_id for m in FAUCET_MODELS[NUM_SEEN:])
_BY_ID = {m.model_id: m for m in FAUCET_MODELS}


def select_models(faucet_types: str | Sequence[str]) -> tuple[FaucetParams, ...]:
    """Resolve `faucet_types` ("seen", "unseen", "all" or model ids) to models."""
    if isinstance(faucet_types, str):
        groups = {"seen": SEEN_MODEL_IDS, "unseen": UNSEEN_MODEL_IDS, "all": tuple(_BY_ID)}
        if faucet_types not in groups:
            raise ValueError(
                f"faucet_types must be one of {sorted(groups)} or a list of model ids, got {faucet_types!r}"
            )
        ids = groups[faucet_types]
    else:
        ids = tuple(faucet_types)
    unknown = [i for i in ids if i not in _BY_ID]
    if unknown or not ids:
        raise ValueError(f"unknown faucet model ids {unknown}; valid: {sorted(_BY_ID)}")
    return tuple(_BY_ID[i] for i in ids)


def _pose(T: np.ndarray) -> sapien.Pose:
    return sapien.Pose(T[:3, 3], mat2quat(T[:3, :3]))


_X_TO_Y = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # capsules/cylinders lie along x
_X_TO_Z = [np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0]


def _add(
    link: Any, kind: str, pose: sapien.Pose, material: Any, color: Sequence[float], **size: Any
) -> None:
    getattr(link, f"add_{kind}_collision")(pose=pose, material=material, **size)
    vis = sapien.render.RenderMaterial(base_color=list(color), metallic=0.8, roughness=0.3)
    getattr(link, f"add_{kind}_visual")(pose=pose, material=vis, **size)


def build_faucet(
    scene: Any, p: FaucetParams, name: str, scene_idxs: list[int] | None = None
) -> Articulation:
    """Build one faucet articulation (root fixed, one revolute handle joint named "switch")."""
    builder = scene.create_articulation_builder()
    builder.set_scene_idxs(scene_idxs)
    builder.initial_pose = sapien.Pose([FAUCET_X, 0.0, 0.0])
    mat = physx.PhysxMaterial(0.8, 0.8, 0.0)
    base = _build_base(builder, p, mat)
    handle = _build_handle(builder, base, p, mat)
    handle.set_joint_name("switch")
    handle.set_joint_properties(
        type="revolute",
        limits=[[0.0, p.joint_limit]],
        pose_in_parent=_pose(p.joint_frame()),
        pose_in_child=sapien.Pose(),
        friction=p.friction,
        damping=p.damping,
    )
    faucet = builder.build(name=name, fix_root_link=True)
    for obj in faucet.links_map["handle"]._objs:
        obj.disable_gravity = True
    for joint in faucet.active_joints:
        joint.set_friction(p.friction)
        joint.set_drive_properties(0.0, p.damping)
    return faucet


_CHROME, _RED = (0.72, 0.72, 0.75, 1), (0.8, 0.15, 0.1, 1)


def _build_base(builder: Any, p: FaucetParams, mat: Any) -> Any:
    """The fixed link: a foot plate, the column and the spout."""
    base = builder.create_link_builder(parent=None)
    base.set_name("base")
    R, H = p.column_radius, p.column_height
    _add(
        base,
        "cylinder",
        sapien.Pose([0, 0, 0.005], _X_TO_Z),
        mat,
        _CHROME,
        radius=R + 0.02,
        half_length=0.005,
    )
    _add(
        base,
        "cylinder",
        sapien.Pose([0, 0, H / 2], _X_TO_Z),
        mat,
        _CHROME,
        radius=R,
        half_length=H / 2,
    )
    spout_z = H - 0.015 if p.placement != "top" else H - 0.012
    _add(
        base,
        "box",
        sapien.Pose([R + 0.04, 0, spout_z]),
        mat,
        _CHROME,
        half_size=[0.045, 0.01, 0.008],
    )
    return base


def _build_handle(builder: Any, base: Any, p: FaucetParams, mat: Any) -> Any:
    """The handle link: the hub and the handle of `p.shape` (bar, round, ball, tee, cross)."""
    chrome, red = _CHROME, _RED
    handle = builder.create_link_builder(base)
    handle.set_name("handle")
    # handle-link frame = joint frame: x the axis, y the handle direction, z the push direction
    r0 = 0.5 * p.hub_radius  # the bar starts inside the hub
    half_len = (p.handle_length - r0) / 2
    mid = sapien.Pose([0, r0 + half_len, 0])
    hub_half = max(p.half_axial, 0.01)
    _add(handle, "cylinder", sapien.Pose(), mat, chrome, radius=p.hub_radius, half_length=hub_half)
    bar = {"half_size": [p.half_axial, half_len, p.half_tangent]}
    if p.shape in ("round", "ball"):
        cap = half_len - p.half_tangent - (2 * p.tip_radius if p.shape == "ball" else 0)
        _add(
            handle,
            "capsule",
            sapien.Pose(mid.p, _X_TO_Y),
            mat,
            red,
            radius=p.half_tangent,
            half_length=max(cap, 0.01),
        )
        if p.shape == "ball":
            tip = sapien.Pose([0, p.handle_length - p.tip_radius, 0])
            _add(handle, "sphere", tip, mat, red, radius=p.tip_radius)
    else:
        _add(handle, "box", mid, mat, red, **bar)
    if p.shape == "tee":
        cross = sapien.Pose([0, p.handle_length - 0.008, 0])
        _add(handle, "box", cross, mat, red, half_size=[p.tip_radius, 0.008, p.half_tangent])
    if p.shape == "cross":  # three more spokes, a quarter turn apart
        for k in (1, 2, 3):
            q = euler2quat(k * np.pi / 2, 0, 0)  # about the axis (x)
            spoke = sapien.Pose(q=q) * mid
            _add(handle, "box", spoke, mat, red, **bar)
    return handle


@register_env("TurnFaucetProc-v1", max_episode_steps=250)
class TurnFaucetProcEnv(BaseEnv):
    """Turn a procedurally built faucet handle past its target angle (see the module docstring)."""

    SUPPORTED_REWARD_MODES = ["dense", "normalized_dense", "sparse", "none"]
    SUPPORTED_ROBOTS = ["panda", "panda_wristcam"]
    agent: Panda

    def __init__(
        self,
        *args: Any,
        robot_uids: str = "panda",
        robot_init_qpos_noise: float = 0.02,
        faucet_types: str | Sequence[str] = "seen",
        reconfiguration_freq: int | None = None,
        num_envs: int = 1,
        **kwargs: Any,
    ):
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self.faucet_types = faucet_types
        self.model_pool = select_models(faucet_types)
        if reconfiguration_freq is None:
            reconfiguration_freq = 1 if num_envs == 1 else 0
        super().__init__(
            *args,
            robot_uids=robot_uids,
            reconfiguration_freq=reconfiguration_freq,
            num_envs=num_envs,
            **kwargs,
        )

    @property
    def _default_sim_config(self) -> SimConfig:
        return SimConfig()

    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        pose = sapien_utils.look_at([-0.4, 0, 0.3], [0, 0, 0.1])
        return [CameraConfig("base_camera", pose=pose, width=128, height=128, fov=np.pi / 2)]

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at([0.5, 0.5, 0.6], [FAUCET_X, 0.0, 0.08])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1)

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict) -> None:
        self.scene_builder = TableSceneBuilder(
            self, robot_init_qpos_noise=self.robot_init_qpos_noise
        )
        self.scene_builder.build()
        picks = self._batched_episode_rng.randint(0, len(self.model_pool))
        self.faucet_params: list[FaucetParams] = [self.model_pool[int(k)] for k in picks]
        faucets, handles = [], []
        for i, p in enumerate(self.faucet_params):
            faucet = build_faucet(self.scene, p, name=f"{p.model_id}-{i}", scene_idxs=[i])
            self.remove_from_state_dict_registry(faucet)
            faucets.append(faucet)
            handles.append(faucet.links_map["handle"])
        self.faucet = Articulation.merge(faucets, name="faucet")
        self.add_to_state_dict_registry(self.faucet)
        self.handle_link = Link.merge(handles, name="handle")
        with torch.device(self.device):
            self.target_angle = torch.tensor(
                [p.target_angle for p in self.faucet_params], dtype=torch.float32
            )
            self.init_angle = torch.zeros(self.num_envs)
            self.target_angle_diff = self.target_angle - self.init_angle
            self.contact_radius = torch.tensor(
                [p.contact_radius for p in self.faucet_params], dtype=torch.float32
            )
            self.target_joint_axis = torch.zeros((self.num_envs, 3))
            self.target_link_pos = torch.zeros((self.num_envs, 3))

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            self.scene_builder.initialize(env_idx)
            b = len(env_idx)
            rng = self._batched_episode_rng[env_idx.cpu().numpy()].rngs
            xy = np.stack([r.uniform([-0.03, -0.05], [0.03, 0.05]) for r in rng])  # (b, 2)
            yaw = np.array([r.uniform(-np.pi / 12, np.pi / 12) for r in rng])  # (b,)
            p = torch.zeros((b, 3))
            p[:, 0] = FAUCET_X + torch.from_numpy(xy[:, 0]).float()
            p[:, 1] = torch.from_numpy(xy[:, 1]).float()
            q = torch.from_numpy(np.stack([euler2quat(0, 0, y) for y in yaw])).float()
            self.faucet.set_pose(Pose.create_from_pq(p, q))
            self.faucet.set_qpos(torch.zeros((b, 1)))
            self.faucet.set_qvel(torch.zeros((b, 1)))
            if self.gpu_sim_enabled:
                self.scene._gpu_apply_all()
                self.scene.px.gpu_update_articulation_kinematics()
                self.scene.px.step()
                self.scene._gpu_fetch_all()
            self.target_link_pos[env_idx] = self.handle_contact_pos[env_idx]
            joint_pose = self.handle_link.joint.get_global_pose().to_transformation_matrix()
            self.target_joint_axis[env_idx] = joint_pose[env_idx, :3, 0]

    @property
    def current_angle(self) -> torch.Tensor:
        return self.handle_link.joint.qpos  # (N,)

    @property
    def handle_contact_pos(self) -> torch.Tensor:
        """(N, 3) world position of the handle's push point (contact radius along the handle)."""
        T = self.handle_link.pose.to_transformation_matrix()  # (N, 4, 4)
        return T[:, :3, 3] + T[:, :3, 1] * self.contact_radius[:, None]

    def is_handle_contacted(self, min_force: float = CONTACT_FORCE) -> torch.Tensor:
        """(N,) bool: either finger presses on the handle with at least `min_force` newtons."""
        forces = [
            torch.linalg.norm(
                self.scene.get_pairwise_contact_forces(finger, self.handle_link), dim=1
            )
            for finger in (self.agent.finger1_link, self.agent.finger2_link)
        ]
        return (forces[0] >= min_force) | (forces[1] >= min_force)

    def evaluate(self) -> dict[str, torch.Tensor]:
        angle_dist = self.target_angle - self.current_angle
        return dict(
            success=angle_dist < 0,
            angle_dist=angle_dist,
            is_handle_contacted=self.is_handle_contacted(),
        )

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        obs = dict(
            tcp_pose=self.agent.tcp.pose.raw_pose,
            target_angle_diff=self.target_angle_diff,
            target_joint_axis=self.target_joint_axis,
            target_link_pos=self.target_link_pos,
        )
        if self.obs_mode_struct.use_state:
            obs["handle_link_pos"] = self.handle_contact_pos
            obs["angle_dist"] = self.target_angle - self.current_angle
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        reach = 1 - torch.tanh(
            5 * torch.linalg.norm(self.agent.tcp.pose.p - self.handle_contact_pos, dim=1)
        )
        turned = torch.clamp(self.current_angle / self.target_angle, 0, 1)
        reward = reach + info["is_handle_contacted"].float() + 5 * turned
        reward[info["success"]] = 10.0
        return reward

    def compute_normalized_dense_reward(
        self, obs: Any, action: torch.Tensor, info: dict
    ) -> torch.Tensor:
        return self.compute_dense_reward(obs=obs, action=action, info=info) / 10.0


def model_table() -> list[dict[str, Any]]:
    """Every faucet model's parameters with its split, for reports."""
    return [
        {"split": "seen" if m.model_id in SEEN_MODEL_IDS else "unseen", **asdict(m)}
        for m in FAUCET_MODELS
    ]


__all__ = [
    "FAUCET_MODELS",
    "SEEN_MODEL_IDS",
    "UNSEEN_MODEL_IDS",
    "FaucetParams",
    "TurnFaucetProcEnv",
    "build_faucet",
    "make_faucet_models",
    "model_table",
    "select_models",
]
