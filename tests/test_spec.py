"""bench/spec.py: a run resolved once, and ids that follow its contents (issue 28)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from bench.errors import BenchError
from bench.profiles import PROFILES
from bench.spec import RunSpec, resolve, spec_version

CASES = {
    "run": dict(method="infocon", task="StackCube", profile="cpu", policy="cotpc", seed=2),
    "label": dict(method="awe", task="PickCube", profile="quick", seed=1),
    "none": dict(method="none", task="PickCube", profile="smoke", policy="bc"),
    "overrides": dict(
        method="uniform",
        task="PickCube",
        profile="quick",
        policy="dt_keys",
        overrides={"num_slots": 3},
        train_overrides={"iters": 40},
        num_demos=7,
        gt_convention="infocon",
        privileged_obs=True,
    ),
}


def _resolve(case: dict) -> RunSpec:
    c = dict(case)
    return resolve(c.pop("method"), c.pop("task"), c.pop("profile"), **c)


@pytest.mark.parametrize("name", list(CASES))
def test_spec_round_trips_through_json(name):
    spec = _resolve(CASES[name])
    doc = json.loads(json.dumps(spec.to_json()))  # what spec.json holds
    back = RunSpec.from_json(doc)
    assert back == spec
    assert (back.config_id, back.label_id) == (spec.config_id, spec.label_id)
    assert doc["config_id"] == spec.config_id


def test_every_resolved_field_enters_the_config_id_and_the_seed_does_not():
    base = dict(method="awe", task="PickCube", profile="quick", policy="cotpc")
    ref = _resolve(base)
    changed = {
        "task": dict(base, task="StackCube"),
        "profile": dict(base, profile="cpu"),
        "labeller": dict(base, method="uniform"),
        "labeller config": dict(base, overrides={"num_slots": 4}),
        "policy": dict(base, policy="dt_keys"),
        "model": dict(base, train_overrides={"action_chunk": 2}),
        "trainer": dict(base, train_overrides={"lr": 1e-4}),
        "demo count": dict(base, num_demos=9),
        "privileged obs": dict(base, privileged_obs=True),
        "gt convention": dict(base, gt_convention="infocon"),
        "eval splits": dict(base, eval_splits=("val",)),
    }
    ids = {k: _resolve(v).config_id for k, v in changed.items()}
    assert ref.config_id not in ids.values() and len(set(ids.values())) == len(ids)
    assert _resolve(dict(base, seed=5)).config_id == ref.config_id
    # the resolved objects themselves: demo noise and the evaluation budget
    noisy = dataclasses.replace(
        ref, demos=dataclasses.replace(ref.demos, task=ref.task.with_demo_noise(0.1))
    )
    longer = dataclasses.replace(
        ref,
        profile=dataclasses.replace(
            ref.profile, eval=dataclasses.replace(ref.profile.eval, episodes_seen=7)
        ),
    )
    placed = dataclasses.replace(
        ref,
        profile=dataclasses.replace(
            ref.profile, eval=dataclasses.replace(ref.profile.eval, num_workers=5)
        ),
    )
    assert len({ref.config_id, noisy.config_id, longer.config_id}) == 3
    assert placed.config_id == ref.config_id  # worker counts place the work, change no result
    # the labelling part: a longer training keeps the labels' id
    trained = _resolve(dict(base, train_overrides={"iters": 77}))
    assert trained.label_id == ref.label_id != noisy.label_id


def test_a_changed_profile_recipe_is_another_configuration(monkeypatch):
    """The bug the ids fix: the `cpu` recipe changed under the same name (action chunks) and
    old and new runs pooled into one report cell."""
    before = resolve("ground_truth", "StackCube", "cpu", policy="cotpc")
    cpu = PROFILES["cpu"]
    monkeypatch.setitem(
        PROFILES,
        "cpu",
        dataclasses.replace(cpu, eval=dataclasses.replace(cpu.eval, episodes_unseen=50)),
    )
    after = resolve("ground_truth", "StackCube", "cpu", policy="cotpc")
    assert after.profile.name == before.profile.name and after.overrides == before.overrides == ()
    assert after.config_id != before.config_id and after.label_id == before.label_id


def test_resolve_refuses_bad_input_before_anything_exists(tmp_path):
    with pytest.raises(BenchError, match="valid methods"):
        resolve("nope", "PickCube")
    with pytest.raises(BenchError, match="exclude each other"):
        resolve("awe", "PickCube", demos=tmp_path / "x.h5", num_demos=3)
    with pytest.raises(BenchError, match="learns from key states"):
        resolve("none", "PickCube", policy="cotpc")
    with pytest.raises(BenchError, match="unknown method"):
        resolve("none", "PickCube")  # a label-only run needs a labeller
    assert not list(Path(tmp_path).iterdir())


# -- a store with an old and a changed recipe --------------------------------------------------


def _log(tr, run: RunSpec, kind: str, **extra) -> str:
    tags = {
        "kind": kind,
        "method": run.method,
        "task": run.task.name,
        "profile": run.profile.name,
        "seed": str(run.seed),
        **({"policy": run.policy.name} if run.policy else {}),
        **run.tags(),
        **extra,
    }
    rid = tr.start_run("x", tags)
    tr.log_metrics(rid, {"eval/success_once/seen": 0.5})
    tr.end_run(rid)
    return rid


def test_a_report_keeps_an_old_and_a_changed_recipe_apart(tmp_path, monkeypatch):
    from bench.tracking import MlflowTracker
    from reports.runs import RunSource, current_ids, select

    tr = MlflowTracker(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "art")
    today = resolve("awe", "PickCube", "quick", policy="cotpc")
    quick = PROFILES["quick"]
    old_profile = dataclasses.replace(quick, eval=dataclasses.replace(quick.eval, episodes_seen=9))
    old = dataclasses.replace(today, profile=old_profile)
    new_id, old_id = _log(tr, today, "run"), _log(tr, old, "run")
    current_ids.cache_clear()
    with RunSource(tr.tracking_uri) as src:
        runs = src.load()
    variant = dict(zip(runs["run_id"], runs["variant"], strict=True))
    assert variant[new_id] == "" and variant[old_id] == f"recipe {old.config_id[:8]}"
    kept, dropped = select(runs)
    assert set(kept["run_id"]) == {new_id, old_id} and dropped == 0  # two cells, not one


def _bench(argv: list[str], capsys) -> tuple[int, str]:
    from bench.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    out = capsys.readouterr()
    return int(e.value.code or 0), out.out + out.err


def test_bench_migrate_gives_old_runs_the_ids_of_their_recorded_configuration(tmp_path, capsys):
    """An old-scheme store: a full run of today's recipe and one of another trainer budget,
    each with its config.json; `bench migrate` retags them (the old id kept), idempotently."""
    from bench.pipeline import _config_doc
    from bench.tracking import MlflowTracker, write_json_artifact
    from bench.variants import pure_config_id

    tr = MlflowTracker(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "mlartifacts")
    today = resolve("uniform", "PickCube", "quick", policy="cotpc", seed=1)
    other = dataclasses.replace(today, train=dataclasses.replace(today.train, iters=17))
    ids = {}
    for name, spec in (("today", today), ("other", other)):
        tags = {
            "kind": "run",
            "method": "uniform",
            "task": "PickCube",
            "profile": "quick",
            "seed": "1",
            "config_id": pure_config_id("quick"),  # the old scheme: both runs share it
            "overrides": "{}",
            "gt_convention": "cotpc",
        }
        rid = tr.start_run(name, tags)
        cfg = _config_doc(spec, None) | {
            "labeller": json.loads(json.dumps(spec.to_json()))["labeller_config"]
        }
        write_json_artifact(tr, rid, cfg, "config.json")
        tr.end_run(rid)
        ids[name] = rid
    code, out = _bench(["migrate", "--workdir", str(tmp_path)], capsys)
    assert code == 0 and "2 run(s) given resolved ids" in out, out
    got = {n: tr.client.get_run(r).data.tags for n, r in ids.items()}
    assert got["today"]["config_id"] == today.config_id and got["today"]["spec"] == spec_version()
    assert got["other"]["config_id"] == other.config_id != today.config_id
    assert got["today"]["config_id_v1"] == pure_config_id("quick")
    code, out = _bench(["migrate", "--workdir", str(tmp_path)], capsys)
    assert f"0 run(s) given resolved ids (spec {spec_version()}), 2 already had them" in out
    # a config field added since: the runs (a spec tag, still no spec.json) migrate again
    for rid in ids.values():
        tr.client.set_tag(rid, "spec", "2.older")
    code, out = _bench(["migrate", "--workdir", str(tmp_path)], capsys)
    assert code == 0 and "2 run(s) given resolved ids" in out and "left as" not in out, out
    again = tr.client.get_run(ids["today"]).data.tags
    assert again["config_id"] == today.config_id and again["spec"] == spec_version()
    assert again["config_id_v1"] == pure_config_id("quick")  # the first id, kept
    code, out = _bench(["migrate", "--workdir", str(tmp_path / "nothing")], capsys)
    assert code == 2 and "no tracking store" in out and "Traceback" not in out


def test_migrate_recomputes_ids_a_field_added_since_would_change(tmp_path, capsys):
    """A run whose spec.json predates a config field (here the evaluation's `seed_filter`) is
    retagged from its spec.json, the new field at its default: its id becomes today's."""
    from bench.tracking import MlflowTracker, write_json_artifact

    tr = MlflowTracker(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "mlartifacts")
    today = resolve("uniform", "PickCube", "quick", policy="cotpc")
    doc = json.loads(json.dumps(today.to_json()))
    del doc["profile"]["eval"]["seed_filter"]  # as written before the field existed
    rid = _log(tr, today, "run", spec="2.older", config_id="an-id-of-older-fields")
    write_json_artifact(tr, rid, doc, "spec.json")
    code, out = _bench(["migrate", "--workdir", str(tmp_path)], capsys)
    tags = tr.client.get_run(rid).data.tags
    assert code == 0 and "1 run(s) given resolved ids" in out
    assert tags["config_id"] == today.config_id and tags["spec"] == spec_version()
    assert "config_id_v1" not in tags  # only runs from before spec.json keep their first id
