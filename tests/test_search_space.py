"""Search spaces as data (bench/search_space.py): declared on labellers and policies, drawn by
one function (sweeps/spaces.py), validated at registration."""

from __future__ import annotations

from dataclasses import dataclass

import optuna
import pytest

from bench.errors import BenchError
from bench.labelling import Labeller, get_spec, register, registry
from bench.search_space import Param, choice, int_range, log_range, scale_range
from sweeps import spaces

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _first_trial(seed: int = 3) -> optuna.Trial:
    return optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed)).ask()


# The first RandomSampler(seed=3) draw of the `suggest_<method>` functions these declarations
# replaced (sweeps/spaces.py before issue 28; run on that tree): the same seed, the same values.
BEFORE = {
    ("infocon", "quick", None): {
        "ema": 0.9702956868973532,
        "lam": 0.001263559813738167,
        "lam_rec": 0.2607928288639961,
        "lr": 4.659855554936753e-05,
        "num_concepts": 10,
        "pretrain_iters": 111,  # 250 (quick) x pretrain_scale 0.444...
        "tau": 0.058617324742827624,
        "time_amp": 0.3907661703674532,
    },
    ("seqnmf", "quick", None): {
        "inputs": "state_action",
        "lag": 43,
        "lam": 7.459577266393838e-05,
        "lam_l1": 0.01051127044935197,
        "num_factors": 8,
        "threshold": 0.735768172608593,
    },
    ("awe_threshold", "smoke", ("features", "ee")): {
        "features": "ee",
        "force_gripper": True,
        "threshold": 0.04491523825137997,
    },
    ("keyframe", "cpu", None): {"min_rest": 9, "rest_threshold": 0.001263559813738167},
}


@pytest.mark.parametrize("key", list(BEFORE), ids=lambda k: f"{k[0]}-{k[1]}")
def test_declared_spaces_draw_what_the_functions_drew(key):
    method, profile, fixed = key
    ov = spaces.labeller_overrides(
        _first_trial(), method, profile, dict([fixed]) if fixed else None
    )
    want = BEFORE[key]
    assert set(ov) == set(want)
    for k, v in want.items():
        assert ov[k] == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k


def test_suggest_draws_in_order_renames_scales_and_skips_fixed():
    @dataclass(frozen=True)
    class Base:
        iters: int = 400

    space = {
        "a": log_range(1e-3, 1.0),
        "n": int_range(2, 4),
        "iters": scale_range(0.5, 2.0, key="iters_scale"),
        "f": choice("x", "y"),
    }
    trial = _first_trial(0)
    ov = spaces.suggest(trial, space, Base(), fixed={"f"}, prefix="p.")
    assert list(trial.params) == ["p.a", "p.n", "p.iters_scale"]  # declared order, `key`
    assert set(ov) == {"a", "n", "iters"}  # the fixed field is not drawn
    assert ov["iters"] == max(1, round(400 * trial.params["p.iters_scale"]))
    with pytest.raises(BenchError, match="profile.s config"):
        spaces.suggest(_first_trial(0), {"iters": space["iters"]})


def test_params_validate_themselves():
    with pytest.raises(ValueError, match="empty"):
        int_range(3, 3)
    with pytest.raises(ValueError, match="positive"):
        log_range(0.0, 1.0)
    with pytest.raises(ValueError, match="choices"):
        choice()
    with pytest.raises(ValueError, match="float"):
        Param("int", 1, 4, scales=True)


def test_every_labeller_space_names_config_fields():
    """Registration checked it; presets share their class's space, ablations are not listed."""
    for name, spec in registry().items():
        fields = set(spec.cls.Config.__dataclass_fields__)
        assert set(spec.search_space) <= fields, name
    assert spaces.tunable() == ["awe", "awe_threshold", "infocon", "keyframe", "seqnmf"]
    assert spaces.space_for("infocon_no_pretrain") == get_spec("infocon").search_space


@dataclass(frozen=True)
class _Cfg:
    num_slots: int = 2


@dataclass(frozen=True)
class _NoSlots:
    x: int = 0


def _labeller(config: type, **attrs) -> type:
    return type("T", (Labeller,), {"Config": config, "label": lambda s, t: None, **attrs})


def test_register_checks_the_space_and_the_source_of_k():
    with pytest.raises(ValueError, match="names no Config field"):
        register("bad_space_labeller", description="x")(
            _labeller(_Cfg, search_space={"nope": int_range(1, 3)})
        )
    with pytest.raises(TypeError, match="Param"):
        register("bad_param_labeller", description="x")(
            _labeller(_Cfg, search_space={"num_slots": (1, 3)})
        )
    with pytest.raises(TypeError, match="num_slots"):
        register("no_k_labeller", description="x")(_labeller(_NoSlots))
    reg = registry()
    assert not {"bad_space_labeller", "bad_param_labeller", "no_k_labeller"} & set(reg)


def test_num_slots_comes_from_the_config_unless_overridden():
    assert _labeller(_Cfg)(_Cfg(num_slots=7), None).num_slots == 7
    assert _labeller(_NoSlots, num_slots=1)(_NoSlots(), None).num_slots == 1
