"""Overrides (--set, --train, sweep spaces): one validator, type-checked before anything runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import optuna
import pytest
import typer
from typer.testing import CliRunner

from bench.errors import BenchError
from bench.labelling import get_spec
from bench.overrides import check_overrides
from bench.tracking import NullTracker


@dataclass(frozen=True)
class _Cfg:
    n: int = 1
    lr: float = 0.1
    flag: bool = True
    name: str = "x"
    maybe: float | None = None
    dims: tuple[int, ...] = (1, 2)


def test_json_values_are_checked_and_converted():
    out = check_overrides(_Cfg, {"n": 3, "lr": 1, "flag": False, "maybe": None, "dims": [4]}, "t")
    assert out == {"n": 3, "lr": 1.0, "flag": False, "maybe": None, "dims": (4,)}
    assert isinstance(out["lr"], float) and isinstance(out["dims"], tuple)
    assert check_overrides(_Cfg, {"maybe": 2}, "t") == {"maybe": 2.0}


@pytest.mark.parametrize(
    "field,value,expected",
    [
        ("n", "abc", "expected int"),
        ("n", True, "expected int"),  # JSON true is not an integer here
        ("n", 1.5, "expected int"),
        ("lr", "fast", "expected float"),
        ("flag", 1, "expected bool"),
        ("name", 3, "expected str"),
        ("maybe", "x", "expected float | null"),
        ("dims", [1, "a"], "expected tuple[int, ...]"),
        ("dims", 3, "expected tuple[int, ...]"),
    ],
)
def test_wrong_types_fail_with_one_line_naming_field_value_and_type(field, value, expected):
    with pytest.raises(BenchError) as e:
        check_overrides(_Cfg, {field: value}, "t")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"t: {field}={value!r}") and expected in msg


def test_unknown_fields_fail():
    with pytest.raises(BenchError, match=r"t: unknown config field\(s\) bogus; valid: dims"):
        check_overrides(_Cfg, {"bogus": 1}, "t")


def test_labeller_config_uses_the_validator():
    """--set num_slots=abc used to end in a TypeError inside AWEConfig.__post_init__."""
    with pytest.raises(BenchError, match=r"awe: num_slots='abc' is a string, expected int"):
        get_spec("awe").make_config("smoke", {"num_slots": "abc"})
    with pytest.raises(BenchError, match="unknown config field"):
        get_spec("last_state").make_config("smoke", {"bogus": 1})


def test_train_overrides_fail_before_any_work(tmp_path, monkeypatch):
    """`bench run --train iters=abc`: refused before demos (it used to crash deep in tqdm)."""
    import bench.pipeline as pipeline

    def no_demos(*a, **k):
        raise AssertionError("demos started with an invalid --train value")

    monkeypatch.setattr(pipeline, "demos_stage", no_demos)
    from bench.spec import resolve

    with pytest.raises(BenchError, match=r"train: iters='abc' is a string, expected int"):
        spec = resolve("awe", "PickCube", "smoke", policy="cotpc", train_overrides={"iters": "abc"})
        pipeline.run(spec, workdir=tmp_path, tracker=NullTracker())


def test_sweep_spaces_use_the_validator():
    from sweeps import spaces

    trial = optuna.trial.FixedTrial({"train.lr": 1e-3, "train.key_loss_weight": 0.1})
    with pytest.raises(BenchError, match=r"train: batch_size='big' is a string, expected int"):
        spaces.train_overrides(trial, "smoke", {"batch_size": "big"})
    out = spaces.train_overrides(trial, "smoke", {"grad_clip": 1})
    assert out["grad_clip"] == 1.0 and isinstance(out["grad_clip"], float)
    trial = optuna.trial.FixedTrial({"num_slots": 4, "features": "full"})
    with pytest.raises(BenchError, match=r"awe: num_slots='four' is a string, expected int"):
        spaces.labeller_overrides(trial, "awe", "smoke", {"num_slots": "four"})


def test_every_profiles_trainer_config_passes_its_own_validator():
    import dataclasses

    from bench.policies import registry
    from bench.profiles import PROFILES

    for spec in registry().values():
        for p in PROFILES:
            train = spec.make_configs(p)[1]
            fields = dataclasses.asdict(train)
            assert check_overrides(type(train), fields, "train") == fields


# ---- the sweep command validates before it creates anything --------------------------------


def _sweep(args: list[str], wd: Path):
    from sweeps.cli import sweep

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(sweep)
    base = ["--method", "awe", "--task", "PickCube", "--profile", "smoke", "--trials", "1"]
    return CliRunner().invoke(app, [*base, *args, "--workdir", str(wd), "--tracking-uri", "none"])


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--objective", "nope"], "unknown objective 'nope'"),
        (["--set", "num_slots=abc"], "awe: num_slots='abc'"),
        (["--train", "iters=abc"], "train: iters='abc'"),
        (["--sampler", "grid"], "unknown sampler 'grid'"),
    ],
)
def test_sweep_rejects_bad_options_before_creating_the_study(args, needle, tmp_path, monkeypatch):
    import sweeps.driver as driver

    def no_demos(*a, **k):
        raise AssertionError("the sweep went past validation")

    monkeypatch.setattr(driver, "_prepare_demos", no_demos)
    res = _sweep(args, tmp_path / "w")
    assert isinstance(res.exception, BenchError) and needle in str(res.exception)
    assert "study" not in res.output  # no "study ... in ...: N trials" line either
    assert not (tmp_path / "w").exists()  # no journal, no MLflow store
