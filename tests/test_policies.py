"""The policy registry: one contract test over every registered policy, the Decision
Transformer's mask and key-state targets, registry validation, and the CLI's bad input."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.errors import BenchError
from bench.policies import (
    NO_LABELS,
    PolicyKind,
    check_pairing,
    get_policy,
    register_policy,
    registry,
)
from bench.policies.config import FitConfig
from bench.policies.registry import _REGISTRY
from bench.search_space import log_range
from bench.tracking import NullTracker
from bench.types import Trajectory

S_FULL, A, K = 8, 3, 2
OBS_INDEX = np.array([0, 1, 2, 3, 5, 6, 7])  # the learner view drops column 4 (privileged)
SHORT = {
    "iters": 12,
    "batch_size": 8,
    "lr": 1e-3,
    "warmup_iters": 3,
    "log_every": 2,
    "ckpt_every": 4,
}


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def synthetic(n: int = 6, seed: int = 0) -> tuple[list[Trajectory], list[np.ndarray]]:
    """Learner-view trajectories (S = 7) whose action is a function of the state; K = 2 slots,
    the first absent in every other trajectory."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(len(OBS_INDEX), A)) * 0.3
    trajs, keys = [], []
    for i in range(n):
        T = int(rng.integers(12, 30))
        obs = np.cumsum(rng.normal(size=(T + 1, len(OBS_INDEX))) * 0.2, 0).astype(np.float32)
        trajs.append(
            Trajectory(
                obs=obs, actions=np.tanh(obs[:-1] @ w).astype(np.float32), seed=i, task="Synthetic"
            )
        )
        keys.append(np.array([T // 2, T] if i % 2 else [-1, T], dtype=np.int64))
    return trajs, keys


CONTEXT = 8


def configs(spec, trajs, **train):
    """The smoke profile's configs, resolved for the data, with a short budget (and windows of
    CONTEXT steps for sequence policies)."""
    model, tcfg = spec.make_configs("smoke", SHORT | train)
    if "context" in {f.name for f in dataclasses.fields(model)}:
        model = dataclasses.replace(model, context=CONTEXT)
    return spec.for_data(model, trajs, K), tcfg


def fit(spec, trajs, keys, **kw):
    model, tcfg = configs(spec, trajs)
    kw = {"progress": False, "device": "cpu", "obs_index": OBS_INDEX} | kw
    return spec.fit(trajs, keys if spec.uses_key_states else None, model, tcfg, **kw)


def weights(policy) -> list[torch.Tensor]:
    return [v.detach().clone() for v in policy.model.state_dict().values()]


class InterruptAt(NullTracker):
    """Raises KeyboardInterrupt (as Ctrl-C or SIGTERM would) when step `at` is logged."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def log_metrics(self, run_id, metrics, step=None):
        super().log_metrics(run_id, metrics, step)
        if step == self.at:
            raise KeyboardInterrupt


POLICIES = list(registry())


def test_the_registry_holds_the_issues_policies():
    assert POLICIES[0] == "cotpc" and {"cotpc", "dt", "dt_keys", "bc"} <= set(POLICIES)
    assert {n for n, s in registry().items() if not s.uses_key_states} >= {"dt", "bc"}
    assert get_policy("dt_keys").uses_key_states


# -- the contract, over every registered policy ----------------------------------------------


@pytest.mark.parametrize("name", POLICIES)
def test_configs_for_every_profile(name):
    from bench.profiles import PROFILES

    spec = get_policy(name)
    for profile in PROFILES:
        model, train = spec.make_configs(profile)
        assert dataclasses.is_dataclass(model) and isinstance(train, FitConfig)
        with pytest.raises(dataclasses.FrozenInstanceError):
            train.iters = 1  # type: ignore[misc]
    assert spec.make_configs("smoke")[1].iters < spec.make_configs("quick")[1].iters
    assert spec.make_configs("quick")[1].state_noise == 0.2  # input noise available to all
    assert spec.make_configs("smoke", {"lr": 1}, seed=3)[1].lr == 1.0
    with pytest.raises(BenchError, match="train: unknown config field"):
        spec.make_configs("smoke", {"bogus": 1})


@pytest.mark.parametrize("name", POLICIES)
def test_fit_act_save_load(name, tmp_path):
    """Fits synthetic data, acts (B, A) in [-1, 1] on the full observation, and the saved file
    acts identically, past the context window; the file is never loaded as another policy."""
    spec = get_policy(name)
    trajs, keys = synthetic()
    tracker = NullTracker()
    rid = tracker.start_run("t")
    policy = fit(spec, trajs, keys, tracker=tracker, run_id=rid)
    assert {"train/loss", "train/action_loss", "train/lr"} <= set(tracker.runs[rid].metrics)
    loaded = spec.load(policy.save(tmp_path / "p.pt"))
    B, rng = 3, np.random.default_rng(1)
    policy.reset(B)
    loaded.reset(B)
    for _ in range(CONTEXT + 5):  # past the context: the window slides
        obs = rng.normal(size=(B, S_FULL)).astype(np.float32)
        a = policy.act(obs)
        assert a.shape == (B, A) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        np.testing.assert_array_equal(a, loaded.act(obs))
    with pytest.raises(ValueError, match="obs shape"):
        policy.act(np.zeros((B + 1, S_FULL), np.float32))
    other = next(n for n in POLICIES if n != name)
    with pytest.raises(BenchError, match=f"holds a '{name}' policy"):
        get_policy(other).load(tmp_path / "p.pt")


@pytest.mark.parametrize("name", POLICIES)
def test_resume_from_a_checkpoint_gives_the_uninterrupted_weights(name, tmp_path):
    spec = get_policy(name)
    trajs, keys = synthetic()
    full_tracker = NullTracker()
    fid = full_tracker.start_run("full")
    full = fit(spec, trajs, keys, tracker=full_tracker, run_id=fid)
    for stop in (8, 6):  # on a periodic checkpoint; between checkpoints (saved on interrupt)
        d = tmp_path / f"ck{stop}"
        tracker = InterruptAt(stop)
        rid = tracker.start_run("killed")
        with pytest.raises(KeyboardInterrupt):
            fit(spec, trajs, keys, tracker=tracker, run_id=rid, ckpt_dir=d)
        assert torch.load(d / f"{name}_last.pt", weights_only=False)["iter"] == stop
        resumed = fit(spec, trajs, keys, tracker=tracker, run_id=rid, ckpt_dir=d, resume=True)
        losses = tracker.runs[rid].metrics["train/loss"]
        assert losses == full_tracker.runs[fid].metrics["train/loss"]
        for p1, p2 in zip(weights(full), weights(resumed), strict=True):
            assert torch.equal(p1, p2)
    model, tcfg = configs(spec, trajs, lr=0.5)
    with pytest.raises(BenchError, match="differs"):
        spec.fit(
            trajs,
            keys if spec.uses_key_states else None,
            model,
            tcfg,
            ckpt_dir=d,
            resume=True,
            progress=False,
        )


@pytest.mark.parametrize("name", POLICIES)
def test_training_is_seeded(name):
    spec = get_policy(name)
    trajs, keys = synthetic()
    a, b = fit(spec, trajs, keys), fit(spec, trajs, keys)
    assert all(torch.equal(x, y) for x, y in zip(weights(a), weights(b), strict=True))
    model, tcfg = configs(spec, trajs, seed=1)
    c = spec.fit(trajs, keys if spec.uses_key_states else None, model, tcfg, progress=False)
    assert not all(torch.equal(x, y) for x, y in zip(weights(a), weights(c), strict=True))


# -- the Decision Transformer ------------------------------------------------------------------


def _dt(key_head: bool):
    from bench.policies.dt import DTConfig
    from bench.policies.dt_model import DecisionTransformer

    torch.manual_seed(0)
    cfg = DTConfig(
        state_dim=5,
        action_dim=A,
        context=8,
        n_layer=2,
        n_head=2,
        n_embd=32,
        max_timestep=64,
        key_head=key_head,
    )
    model = DecisionTransformer(cfg).eval()
    torch.nn.init.normal_(model.local_pos, std=0.5)
    return model


def test_causal_mask_pattern():
    from bench.policies.dt_model import causal_mask

    m = causal_mask(6, 2, torch.device("cpu"))
    assert m.shape == (2, 1, 6, 6) and m.dtype == torch.bool
    want = torch.tensor([[j <= i for j in range(6)] for i in range(6)])
    assert torch.equal(m[0, 0], want) and torch.equal(m[1, 0], want)


def test_dt_state_token_sees_only_the_past():
    """s_t's outputs depend on s_<=t and a_<t only: changing s_>t or a_>=t leaves them."""
    model = _dt(key_head=True)
    B, L = 2, model.config.context
    s, a, start = torch.randn(B, L, 5), torch.randn(B, L, A), torch.tensor([0, 5])
    act, key = model(s, a, start)
    assert act.shape == (B, L, A) and key.shape == (B, L, 5)
    s2, a2 = s.clone(), a.clone()
    s2[:, 4:] += 1.0  # states after t = 3
    a2[:, 3:] += 1.0  # actions from a_3 on (s_3 predicts a_3: it must not see it)
    act2, key2 = model(s2, a2, start)
    torch.testing.assert_close(act[:, :4], act2[:, :4])
    torch.testing.assert_close(key[:, :4], key2[:, :4])
    assert not torch.allclose(act[:, 4:], act2[:, 4:])
    r = torch.tensor([3, 6])  # the evaluation path: the action at state r of each window
    torch.testing.assert_close(model.act(s, a, start, r), act[torch.arange(B), r])


def test_upcoming_key_targets_skip_absent_slots_and_ignore_slot_order():
    from bench.policies.dt_model import upcoming_keys

    key_index = torch.tensor([[12, -1, 5]])  # slot order is not time order (InfoCon's concepts)
    key_states = torch.tensor([[[12.0], [99.0], [5.0]]])  # (1, K, S): the obs at each index
    t = torch.tensor([[0, 4, 5, 11, 12, 13]])
    targets, valid = upcoming_keys(key_index, key_states, t)
    assert targets[0, :, 0].tolist()[:4] == [5.0, 5.0, 12.0, 12.0]  # the first key after t
    assert valid.tolist() == [[True, True, True, True, False, False]]  # none after the last
    empty_t, empty_v = upcoming_keys(torch.zeros(1, 0, dtype=torch.long), torch.zeros(1, 0, 1), t)
    assert empty_t.shape == (1, 6, 1) and not empty_v.any()


def test_dt_keys_loss_masks_absent_slots_and_steps_without_an_upcoming_key():
    from bench.policies.dt_model import dt_loss, upcoming_keys

    g = torch.Generator().manual_seed(0)
    B, L, S = 2, 4, 3
    act_pred, key_pred = torch.randn(B, L, A, generator=g), torch.randn(B, L, S, generator=g)
    b = {
        "actions": torch.randn(B, L, A, generator=g),
        "action_mask": torch.ones(B, L, dtype=torch.bool),
        "key_index": torch.tensor([[2, -1], [-1, 1]]),
        "key_states": torch.randn(B, 2, S, generator=g),
        "t": torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]),
    }
    total, act_l, key_l = dt_loss(act_pred, key_pred, b, 0.1)
    moved = dict(b, key_states=b["key_states"].clone())
    moved["key_states"][0, 1] = 1e6  # an absent slot's stored state: never a target
    moved["key_states"][1, 0] = float("nan")
    assert torch.equal(dt_loss(act_pred, key_pred, moved, 0.1)[2], key_l)
    late = key_pred.clone()
    late[0, 2:] = 1e6  # steps at/after the last key of trajectory 0: no upcoming key, no loss
    late[1, 1:] = 1e6
    assert torch.equal(dt_loss(act_pred, late, b, 0.1)[2], key_l)
    targets, valid = upcoming_keys(b["key_index"], b["key_states"], b["t"])
    assert valid.tolist() == [[True, True, False, False], [True, False, False, False]]
    want = ((key_pred - targets) ** 2).mean(-1)[valid].mean()
    torch.testing.assert_close(key_l, want)
    torch.testing.assert_close(total, act_l + 0.1 * key_l)
    act_only = dt_loss(act_pred, None, b, 0.1)  # dt: no key head, the action loss alone
    assert len(act_only) == 2 and torch.equal(act_only[0], act_l)


def test_dt_and_dt_keys_differ_in_the_key_head_only():
    trajs, keys = synthetic()
    dt, dtk = get_policy("dt"), get_policy("dt_keys")
    m_dt, m_dtk = (s.for_data(s.make_configs("smoke")[0], trajs, K) for s in (dt, dtk))
    assert not m_dt.key_head and m_dtk.key_head
    assert dataclasses.replace(m_dtk, key_head=False) == m_dt
    assert "key_loss_weight" not in {f.name for f in dataclasses.fields(dt.cls.Train)}
    assert dtk.make_configs("quick")[1].key_loss_weight == 0.1


# -- registry validation and pairing -----------------------------------------------------------


def _kind(**attrs):
    @dataclasses.dataclass(frozen=True)
    class M:
        state_dim: int = 0

    base = {"Model": M, "Train": FitConfig, "profile_defaults": {}, "search_space": {}}
    return type("Bad", (PolicyKind,), base | attrs)


@pytest.mark.parametrize(
    "attrs,needle",
    [
        ({"profile_defaults": {"smoke": {}, "quick": {}}}, "lacks \\['cpu'\\]"),
        (
            {"profile_defaults": {p: {"optim": {}} for p in ("smoke", "quick", "cpu")}},
            "has \\['optim'\\]",
        ),
        (
            {"profile_defaults": {p: {"train": {"itres": 1}} for p in ("smoke", "quick", "cpu")}},
            "unknown config field",
        ),
        ({"search_space": {"nope": log_range(1.0, 2.0)}}, "names no Train field"),
        (
            {
                "profile_defaults": {
                    p: {"tasks": {"PegInsrtion": {}}} for p in ("smoke", "quick", "cpu")
                }
            },
            "has \\['tasks.PegInsrtion'\\]",
        ),
        (
            {
                "profile_defaults": {
                    p: {"tasks": {"PickCube": {"optim": {}}}} for p in ("smoke", "quick", "cpu")
                }
            },
            "has \\['tasks.PickCube.optim'\\]",
        ),
        (
            {
                "profile_defaults": {
                    p: {"tasks": {"PickCube": {"train": {"itres": 1}}}}
                    for p in ("smoke", "quick", "cpu")
                }
            },
            "unknown config field",
        ),
    ],
)
def test_register_policy_validates_the_entry(attrs, needle):
    with pytest.raises((ValueError, BenchError), match=needle):
        register_policy("bad_policy", description="x")(_kind(**attrs))
    assert "bad_policy" not in registry()


def test_a_task_entry_in_a_profile_is_that_tasks_defaults_only():
    """profile < the profile's `tasks` entry < the run's values < --train; other tasks keep the
    profile's; a run at the task's budget is the profile's row (no override)."""
    from bench.spec import resolve

    own = {"train": {"iters": 7}, "model": {"state_dim": 4}}
    prof = {
        "model": {"state_dim": 3},
        "train": {"iters": 5, "lr": 0.01},
        "tasks": {"PickCube": own},
    }
    name = "task_budget_policy"
    register_policy(name, description="x")(
        _kind(profile_defaults={p: prof for p in ("smoke", "quick", "cpu")}, uses_key_states=False)
    )
    try:
        spec = get_policy(name)
        for task, iters in (("PickCube", 7), ("StackCube", 5), (None, 5)):
            model, train = spec.make_configs("smoke", task=task, seed=2)
            assert (train.iters, train.lr, train.seed) == (iters, 0.01, 2)
            assert model.state_dim == (4 if task == "PickCube" else 3)
        assert spec.make_configs("smoke", {"iters": 9}, task="PickCube")[1].iters == 9
        assert spec.train_defaults("smoke", "PickCube")["iters"] == 7
        pick = resolve("none", "PickCube", "smoke", policy=name)
        assert pick.train.iters == 7 and dict(pick.overrides) == {}
        assert dict(
            resolve(
                "none", "PickCube", "smoke", policy=name, train_overrides={"iters": 5}
            ).overrides
        ) == {"train.iters": 5}
    finally:
        _REGISTRY.pop(name)


def test_register_policy_rejects_duplicates_and_reserved_names():
    with pytest.raises(ValueError, match="twice"):
        register_policy("bc", description="x")(_kind())
    with pytest.raises(ValueError, match="labeller argument"):
        register_policy(NO_LABELS, description="x")(_kind())
    with pytest.raises(TypeError, match="derive PolicyKind"):
        register_policy("bad_policy", description="x")(type("X", (), {}))


def test_pairing_of_policies_and_labellers():
    from bench.spec import labeller_for

    check_pairing(get_policy("bc"), NO_LABELS)
    check_pairing(get_policy("dt_keys"), "infocon")
    with pytest.raises(BenchError, match="--method none"):
        check_pairing(get_policy("dt"), "ground_truth")
    with pytest.raises(BenchError, match="learns from key states"):
        check_pairing(get_policy("cotpc"), NO_LABELS)
    assert labeller_for(get_policy("bc"), NO_LABELS, None) is None
    with pytest.raises(BenchError, match="--set configures a labeller"):
        labeller_for(get_policy("bc"), NO_LABELS, {"num_slots": 3})
    with pytest.raises(BenchError, match="valid policies: cotpc, bc, dt, dt_keys"):
        get_policy("nope")


def test_policy_enters_the_config_id_but_not_the_overrides():
    from bench.spec import resolve

    def tags(policy, method, train=None):
        return resolve(method, "PickCube", "quick", policy=policy, train_overrides=train).tags()

    cot, bc = tags("cotpc", "last_state"), tags("bc", "none")
    dt_keys = tags("dt_keys", "last_state")
    assert len({cot["config_id"], bc["config_id"], dt_keys["config_id"]}) == 3
    assert cot["label_id"] == dt_keys["label_id"]  # the same labels under two policies
    assert bc["overrides"] == cot["overrides"] == "{}"
    # --train is compared with the policy's own budget: bc's batch is its profile value
    bc_batch = get_policy("bc").make_configs("quick")[1].batch_size
    assert tags("bc", "none", {"batch_size": bc_batch}) == bc


# -- the command line ------------------------------------------------------------------------


def _bench(args: list[str], tmp_path: Path, monkeypatch, capsys) -> tuple[int, str, str]:
    """`bench ARGS` in this process; (exit code, stdout, stderr)."""
    from bench.cli import main

    monkeypatch.setenv("BENCH_HOME", str(tmp_path / "wd"))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setattr(sys, "argv", ["bench", *args])
    capsys.readouterr()
    try:
        main()
        code = 0
    except SystemExit as e:
        code = int(e.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize(
    "args,needle",
    [
        (
            ["--policy", "nope", "--method", "ground_truth"],
            "unknown policy 'nope'; valid policies: cotpc, bc, dt, dt_keys",
        ),
        (
            ["--policy", "bc", "--method", "ground_truth"],
            "uses no key states: run it with --method none",
        ),
        (["--method", "none"], "learns from key states"),
        (
            ["--policy", "dt", "--method", "none", "--train", "key_loss_weight=1"],
            "train: unknown config field(s) key_loss_weight",
        ),
        (
            ["--policy", "bc", "--method", "none", "--set", "num_slots=2"],
            "--set configures a labeller",
        ),
    ],
)
def test_bad_policy_input_is_one_line_exit_2(args, needle, tmp_path, monkeypatch, capsys):
    code, _, err = _bench(
        ["run", "--task", "PickCube", "--profile", "smoke", *args], tmp_path, monkeypatch, capsys
    )
    assert code == 2 and err.strip().splitlines() == [f"error: {err.strip()[7:]}"]
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "wd").exists()  # nothing created


def test_policies_listing_and_help(tmp_path, monkeypatch, capsys):
    code, out, _ = _bench(["policies"], tmp_path, monkeypatch, capsys)
    assert code == 0
    lines = out.splitlines()
    assert [ln.split()[0] for ln in lines] == POLICIES
    assert "--method none" in lines[POLICIES.index("bc")] and "[key states]" in lines[0]
    _, run_help, _ = _bench(["run", "--help"], tmp_path, monkeypatch, capsys)
    assert "--policy" in run_help and "none" in run_help
    _, perf_help, _ = _bench(["perf", "policies", "--help"], tmp_path, monkeypatch, capsys)
    assert "--iters" in perf_help and "--profile" in perf_help
    _, sweep_help, _ = _bench(["sweep", "--help"], tmp_path, monkeypatch, capsys)
    assert "--policy" in sweep_help


# -- the pipeline, without the simulator -------------------------------------------------------


@pytest.mark.parametrize("policy,method", [("bc", "none"), ("dt_keys", "ground_truth")])
def test_pipeline_run_trains_the_chosen_policy_and_tags_it(policy, method, monkeypatch, tmp_path):
    """Demos and the evaluator stubbed out: labels (or none), the policy's own budget, tags,
    config.json and the checkpoint folder of one `bench run --policy P --method M`."""
    import json

    from conftest import synthetic_traj

    from bench import pipeline
    from bench.demos import SetIdentity
    from bench.evaluate import EvalResult, SplitResult
    from bench.spec import RunSpec, resolve, spec_version

    trajs = [synthetic_traj(seed=s, S=42, A=8) for s in range(3)]  # PickCube's learner view
    ident = SetIdentity("synthetic", tmp_path / "none.h5", {t.seed: "x" for t in trajs}, {}, None)
    monkeypatch.setattr(
        pipeline, "demos_stage", lambda *a, **k: pipeline.DemoStage(trajs, {}, ident)
    )
    seen = {}

    def fake_eval(trained, spec, trajs, workdir, progress):
        seen["policy"] = trained
        task = spec.task
        ok = np.array([True, False])
        return EvalResult(
            task.name,
            task.horizon,
            {"seen": SplitResult("seen", [0, 1], ok, ok, np.array([3, -1]))},
        )

    monkeypatch.setattr(pipeline, "_evaluate_policy", fake_eval)
    artifacts = {}
    monkeypatch.setattr(
        pipeline, "write_json_artifact", lambda tr, rid, obj, name: artifacts.__setitem__(name, obj)
    )
    tracker = NullTracker()
    spec = resolve(method, "PickCube", "smoke", policy=policy)
    res = pipeline.run(spec, workdir=tmp_path, tracker=tracker, progress=False)
    run = tracker.runs[res.run_id]
    assert run.tags["policy"] == policy and run.tags["method"] == method
    assert run.tags["config_id"] == spec.config_id and run.tags["spec"] == spec_version()
    assert RunSpec.from_json(artifacts["spec.json"]).config_id == spec.config_id
    assert type(seen["policy"]).__name__ == {"bc": "BCPolicy", "dt_keys": "DTKeysPolicy"}[policy]
    assert (res.labels is None) == (method == "none") and (res.his is None) == (method == "none")
    assert ("his" in run.metrics) == (method != "none")
    cfg = json.loads(json.dumps(artifacts["config.json"]))
    assert ("labels.json" in artifacts) == (method != "none")
    assert cfg["policy"] == policy and cfg["train"]["iters"] == 20
    assert cfg["model"]["state_dim"] == 0  # the profile's; the resolved one is in policy.pt
    ckpts = list((tmp_path / "checkpoints" / "PickCube").glob("*/policy.pt"))
    assert len(ckpts) == 1 and get_policy(policy).load(ckpts[0]).config.state_dim == 42
