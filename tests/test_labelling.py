"""Contract test over the whole labeller registry: every registered labeller is covered."""

import json

import numpy as np
import pytest

from bench.errors import BenchError
from bench.labelling import Labeller, check_labels, config_to_dict, get_spec, register, registry
from bench.tasks import get_task
from tests.conftest import synthetic_traj

ALL = sorted(registry())


def _needs_sim(spec) -> bool:
    return spec.cls.needs_env_states


def _contract(spec, task, trajs, ckpt, refit: bool = True, overrides=None):
    a = spec.build(task, "smoke", overrides)
    assert isinstance(a, Labeller) and a.name == spec.name
    assert a.num_slots >= 1
    json.dumps(config_to_dict(a.config))
    a.progress = False
    a.fit(trajs)
    la = [check_labels(a.label(t), a.num_slots, t) for t in trajs]
    for t, x in zip(trajs, la, strict=True):
        present = x[x >= 0]
        assert ((present >= 0) & (present <= t.num_obs - 1)).all()
        np.testing.assert_array_equal(a.label(t), x)  # labelling twice gives the same answer
    assert isinstance(a.diagnostics(la), dict)
    # save -> load into a fresh instance: the same labels (what the pipeline's cache relies on)
    a.save(ckpt)
    assert ckpt.exists() == a.learns(), "a labeller that learns writes its checkpoint"
    c = spec.build(task, "smoke", overrides)
    c.load(ckpt)
    for t, x in zip(trajs, la, strict=True):
        np.testing.assert_array_equal(c.label(t), x, err_msg=f"{spec.name}: save/load differs")
    a.close()
    if refit:  # a second fit with the same config and seed gives the same labels
        b = spec.build(task, "smoke", overrides)
        b.progress = False
        b.fit(trajs)
        for t, x in zip(trajs, la, strict=True):
            np.testing.assert_array_equal(
                b.label(t), x, err_msg=f"{spec.name} is not deterministic"
            )


def _synthetic_pickcube():
    task = get_task("PickCube")
    width = len(task.obs_index())  # the learner view's width: labellers may read its layout
    return task, [synthetic_traj(seed=s, T=70 + 10 * s, S=width) for s in range(3)]


@pytest.mark.parametrize("name", ALL)
def test_registry_contract_synthetic(name, tmp_path):
    spec = get_spec(name)
    if _needs_sim(spec):
        pytest.skip("needs rendered frames (see the sim contract test)")
    task, trajs = _synthetic_pickcube()
    _contract(spec, task, trajs, tmp_path / "labeller.ckpt")


def test_awe_normalised_scale_round_trips(tmp_path):
    """AWE's one learned part (the training set's scale) survives save -> load."""
    task, trajs = _synthetic_pickcube()
    overrides = {"features": "normalised"}
    _contract(get_spec("awe"), task, trajs, tmp_path / "awe.ckpt", overrides=overrides)


@pytest.mark.sim
@pytest.mark.parametrize("name", ALL)
def test_registry_contract_real_demos(name, demo_sets, tmp_path):
    from bench.data import load_demos

    trajs = load_demos(demo_sets("PickCube").path, env_states=True)
    _contract(
        get_spec(name), get_task("PickCube"), trajs, tmp_path / "labeller.ckpt", refit=False
    )  # determinism: synthetic test


def test_time_ordered_labellers():
    t = synthetic_traj(T=60, flag_at=(20,))
    assert get_spec("ground_truth").build(get_task("PickCube")).label(t).tolist() == [20, 60]
    assert get_spec("last_state").build(get_task("PickCube")).label(t).tolist() == [60]


def test_ground_truth_on_hand_built_flag_trace():
    from bench.types import Trajectory

    T = 12
    flags = {
        "is_cubeA_grasped": np.arange(T + 1) >= 4,
        "is_cubeA_on_cubeB_released": np.arange(T + 1) >= 9,
    }
    tr = Trajectory(
        np.zeros((T + 1, 3), np.float32), np.zeros((T, 2), np.float32), 0, "StackCube", flags
    )
    assert get_spec("ground_truth").build(get_task("StackCube")).label(tr).tolist() == [4, 8, 12]


def test_unknown_method_lists_choices():
    with pytest.raises(BenchError) as e:
        get_spec("nope")
    assert "ground_truth" in str(e.value) and "last_state" in str(e.value)


def test_unknown_config_field():
    with pytest.raises(BenchError, match="unknown config field"):
        get_spec("last_state").make_config("smoke", {"bogus": 1})


def test_register_validates():
    with pytest.raises(ValueError, match="twice"):
        register("last_state", description="dup")(type("X", (), {}))
    with pytest.raises(TypeError, match="Config"):
        register("no_config_labeller", description="x")(
            type("Y", (Labeller,), {"label": lambda s, t: None})
        )
    cfg = registry()["last_state"].cls.Config
    with pytest.raises(TypeError, match="subclass"):
        register("no_base_labeller", description="x")(
            type("W", (), {"Config": cfg, "fit": lambda s, t: None, "label": lambda s, t: None})
        )
    with pytest.raises(TypeError, match="save"):  # learns but cannot keep what it learned
        register("no_save_labeller", description="x")(
            type("V", (Labeller,), {"Config": cfg, "fit": lambda s, t: None, "label": len})
        )
    assert not {"no_base_labeller", "no_save_labeller"} & set(registry())


def test_roles_name_registered_labellers():
    """`control` and `ablation_of` are what reports read to place rows: they must make sense."""
    from bench.labelling import ablations, controls

    reg = registry()
    assert controls() == sorted(n for n, s in reg.items() if s.control)
    for base, abl in ablations().items():
        assert base in reg and not reg[base].ablation_of and not reg[base].control
        assert all(reg[a].ablation_of == base and reg[a].cls is reg[base].cls for a in abl)
    assert ablations()["infocon"] == [
        "infocon_discriminative_only",
        "infocon_generative_only",
        "infocon_no_pretrain",
        "infocon_public",
    ]
    ok = type("Z", (Labeller,), {"label": lambda s, t: None})
    ok.Config = reg["last_state"].cls.Config
    with pytest.raises(ValueError, match="ablation_of"):
        register("self_ablation", description="x", ablation_of="self_ablation")(ok)
    with pytest.raises(ValueError, match="ablation_of"):
        register("control_ablation", description="x", control=True, ablation_of="awe")(ok)
    assert "self_ablation" not in registry() and "control_ablation" not in registry()


def test_fit_log_shows_phases_and_logs_to_the_run(capsys):
    """A labeller's fit gets the trainer's progress bar and a run-bound logger from the base."""
    from bench.tracking import NullTracker

    class Fits(Labeller):
        Config = registry()["last_state"].cls.Config

        def fit(self, train, tracker=None, run_id=None):
            log = self.fit_log(tracker, run_id)
            with log.phase("main", 3):
                for it in range(3):
                    log.step({"loss": 1.0 / (it + 1)} if it == 2 else None)
                    log.metrics({"fits/loss": 1.0 / (it + 1)}, it + 1)
            self.history = log.history

    lab = Fits(Fits.Config(), get_task("PickCube"))
    lab.name = "fits"
    tracker = NullTracker()
    rid = tracker.start_run("r")
    lab.fit([], tracker, rid)
    err = capsys.readouterr().err
    assert "fits main" in err and "3/3" in err and "loss=0.3333" in err
    assert [h["step"] for h in lab.history] == [1.0, 2.0, 3.0]
    assert tracker.runs[rid].metrics["fits/loss"] == [(1, 1.0), (2, 0.5), (3, 1 / 3)]
    lab.progress = False
    lab.fit([], tracker, rid)
    assert "fits main" not in capsys.readouterr().err


def test_throughput_hook_defaults_to_none_measured():
    from bench.labelling import labeller_throughput

    with pytest.raises(BenchError, match="no throughput"):
        labeller_throughput("awe", [16])
    assert get_spec("infocon").cls.throughput.__func__ is not Labeller.throughput.__func__


def test_a_field_added_later_keys_nothing_at_its_default():
    """A `LATER` field (InfoCon's matmul_dtype) is absent from the config's dict at its default,
    so archived runs keep their ids, and present (so it re-keys) at any other value."""
    from methods.infocon.config import InfoConConfig

    base = config_to_dict(InfoConConfig())
    assert "matmul_dtype" not in base and "recompute_mlp" in base  # an ordinary field stays
    bf16 = config_to_dict(InfoConConfig(matmul_dtype="bfloat16"))
    assert bf16 == base | {"matmul_dtype": "bfloat16"}
    # set to its default it is no override either: the run is the plain cell's, same id, tags
    from bench.spec import resolve

    plain = resolve("infocon", "PickCube", "cpu")
    same = resolve("infocon", "PickCube", "cpu", overrides={"matmul_dtype": "float32"})
    other = resolve("infocon", "PickCube", "cpu", overrides={"matmul_dtype": "bfloat16"})
    assert same.overrides == plain.overrides == () and same.config_id == plain.config_id
    assert other.overrides == (("labeller.matmul_dtype", "bfloat16"),)
    assert other.config_id != plain.config_id
