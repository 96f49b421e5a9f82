import numpy as np
import pytest

from bench.errors import BenchError
from bench.tasks import all_tasks, get_task


@pytest.mark.parametrize("name", ["PickCube", "pickcube", "PickCube-v1", "PICKCUBE-V1"])
def test_lookup_names_and_aliases(name):
    assert get_task(name).name == "PickCube"


def test_maniskill_id_alias():
    assert get_task("PegInsertionSide-v1").name == "PegInsertion"


def test_unknown_task_lists_choices():
    with pytest.raises(BenchError) as e:
        get_task("Nope")
    msg = str(e.value)
    assert "Nope" in msg and "PickCube" in msg and "StackCube" in msg and "\n" not in msg


def test_stock_turn_faucet_points_to_the_procedural_task():
    with pytest.raises(BenchError, match=r"--task TurnFaucet \(procedural faucets\)") as e:
        get_task("TurnFaucet-v1")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("task", all_tasks(), ids=lambda t: t.name)
def test_registry_entries(task):
    assert (
        task.horizon > 0 and task.control_mode == "pd_joint_delta_pos" and task.obs_mode == "state"
    )
    unseen = set(task.unseen_seeds(500))
    assert min(unseen) >= task.max_demo_seed  # demo seeds are < max_demo_seed: disjoint
    for ks in task.key_states:
        assert ks.flag in task.predicates


def test_ground_truth_keys_offsets():
    t = get_task("StackCube")
    n = 11
    flags = {
        "is_cubeA_grasped": np.arange(n) >= 3,
        "is_cubeA_on_cubeB_released": np.arange(n) >= 8,
    }
    # grasp: the obs after the first step it holds (index 3); on-B-released: that step itself (7); end 10
    assert t.ground_truth_keys(flags).tolist() == [3, 7, 10]


def test_ground_truth_conventions_cotpc_default_and_infocon():
    t = get_task("StackCube")
    n = 11
    flags = {
        "is_cubeA_grasped": np.arange(n) >= 3,
        "is_cubeA_on_cubeB_released": np.arange(n) >= 8,
    }
    assert t.ground_truth_keys(flags, "cotpc").tolist() == [3, 7, 10]
    # InfoCon's his.py: one step earlier, except "released" (the same step); the end is the end
    assert t.ground_truth_keys(flags, "infocon").tolist() == [2, 7, 10]
    at_reset = {"is_grasped": np.ones(5, bool)}  # holds at obs 0: clipped, never -1
    assert get_task("PickCube").ground_truth_keys(at_reset, "infocon").tolist() == [0, 4]
    with pytest.raises(BenchError, match="valid: cotpc, infocon"):
        t.ground_truth_keys(flags, "paper")


def test_ground_truth_missing_predicate_is_absent():
    t = get_task("PickCube")
    assert t.ground_truth_keys({"is_grasped": np.zeros(5, bool)}).tolist() == [-1, 4]


def test_demo_noise_variant_names_its_recipe():
    from bench.errors import BenchError

    t = get_task("PickCube")
    assert (
        t.demo_version == t.solver_version and t.with_demo_noise(0).demo_version == t.solver_version
    )
    assert t.with_demo_noise(0.1).demo_version == t.solver_version + "-dart0.1"
    with pytest.raises(BenchError, match="demo_noise"):
        t.with_demo_noise(-1)


def test_profile_demo_noise_overrides_the_profile_per_task():
    """A task's `profile_demo_noise` entry replaces the profile's level for that profile only,
    and names its own sets; tasks without one (PickCube, StackCube) keep the profile's."""
    import dataclasses

    from bench.profiles import get_profile

    cpu, smoke = get_profile("cpu"), get_profile("smoke")
    for name in ("PickCube", "StackCube"):  # the cpu sets in use: "-dart0.1", unchanged
        assert get_task(name).for_profile(cpu).demo_version == "ms3.0.1-mp-2-dart0.1"
    t = dataclasses.replace(get_task("PickCube"), profile_demo_noise={"cpu": 0.02, "quick": 0.0})
    assert t.for_profile(cpu).demo_noise == 0.02
    assert t.for_profile(cpu).demo_version == t.solver_version + "-dart0.02"
    assert t.for_profile(get_profile("quick")).demo_version == t.solver_version
    assert t.for_profile(smoke).demo_noise == smoke.demo_noise == 0.0


@pytest.mark.parametrize("noise", [{"cpux": 0.1}, {"cpu": -0.1}])
def test_register_rejects_unknown_profiles_and_negative_noise(noise):
    import dataclasses

    from bench.tasks import register

    t = dataclasses.replace(get_task("PickCube"), name="X", env_id="X-v1", profile_demo_noise=noise)
    with pytest.raises(ValueError, match="profile_demo_noise needs profile names"):
        register(t)


def test_flat_layout_follows_maniskill_flattening_order():
    from bench.sim import flat_layout

    z = lambda *s: np.zeros((2, *s))  # noqa: E731  (batched: 2 envs)
    state = {
        "agent": {"qpos": z(9), "qvel": z(9)},
        "extra": {"flag": z(), "pose": z(7), "m": z(2, 3)},
    }
    assert flat_layout(state) == (("qpos", 9), ("qvel", 9), ("flag", 1), ("pose", 7), ("m", 6))


def test_undeclared_layout_is_read_once_and_checks_privileged_entries(monkeypatch):
    """An entry without obs_layout asks the simulator (bench.sim.read_obs_layout) once per
    process; a privileged entry the read layout lacks is a one-line BenchError."""
    import dataclasses

    import bench.sim

    calls = []
    read = (("qpos", 9), ("qvel", 9), ("is_grasped", 1), ("tcp_pose", 7))
    monkeypatch.setattr(bench.sim, "read_obs_layout", lambda task: calls.append(task) or read)
    t = dataclasses.replace(get_task("PickCube"), env_id="FakeCube-v9", obs_layout=())
    assert t.layout == read and t.obs_dim == 26 and t.obs_slice("tcp_pose") == slice(19, 26)
    assert len(t.obs_index()) == 25 and len(calls) == 1  # the second use reads the cache
    lacking = dataclasses.replace(t, env_id="FakeCube-v8", privileged_obs=("contact",))
    with pytest.raises(BenchError, match=r"privileged_obs \['contact'\] are not entries") as e:
        lacking.obs_index()
    assert "\n" not in str(e.value)
