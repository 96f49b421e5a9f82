"""End to end through the `bench` console script (real demos, CoTPC, ManiSkill, MLflow)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = [sys.executable, "-m", "bench.cli"]


def bench(*args, workdir: Path, check=True, timeout=900):
    out = subprocess.run(
        [*BENCH, *args, "--workdir", str(workdir)], capture_output=True, text=True, timeout=timeout
    )
    if check and out.returncode != 0:
        raise AssertionError(
            f"bench {' '.join(args)} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
        )
    return out


@pytest.mark.parametrize(
    "args,needle",
    [
        (["run", "--method", "nope", "--task", "PickCube"], "valid methods"),
        (["run", "--method", "ground_truth", "--task", "Nope"], "valid tasks"),
        (
            ["run", "--method", "ground_truth", "--task", "PickCube", "--profile", "huge"],
            "valid profiles",
        ),
        (
            [
                "label",
                "--method",
                "last_state",
                "--task",
                "PickCube",
                "--set",
                "bogus=1",
                "--profile",
                "smoke",
            ],
            "unknown config field",
        ),
        (["demos", "--task", "PickCube", "--num", "-3"], "greater than or equal to 1"),
        (
            [
                "run",
                "--method",
                "awe",
                "--task",
                "PickCube",
                "--profile",
                "smoke",
                "--train",
                "iters=abc",
            ],
            "train: iters='abc' is a string, expected int",
        ),
        (
            [
                "label",
                "--method",
                "awe",
                "--task",
                "PickCube",
                "--profile",
                "smoke",
                "--set",
                "num_slots=abc",
            ],
            "awe: num_slots='abc' is a string, expected int",
        ),
        (
            ["sweep", "--method", "awe", "--task", "PickCube", "--objective", "nope"],
            "unknown objective 'nope'",
        ),
    ],
)
def test_bad_input_exit_2_one_line(args, needle, tmp_path):
    out = bench(*args, workdir=tmp_path, check=False)
    assert out.returncode == 2, out.stderr
    err = out.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in out.stderr


def test_tasks_and_methods_listing(tmp_path):
    t = (
        bench("tasks", workdir=tmp_path).stdout
        if False
        else subprocess.run([*BENCH, "tasks"], capture_output=True, text=True).stdout
    )
    assert "PickCube" in t and "PegInsertionSide-v1" in t
    m = subprocess.run([*BENCH, "methods"], capture_output=True, text=True).stdout
    assert "ground_truth" in m and "last_state" in m


@pytest.mark.sim
@pytest.mark.xdist_group("smoke_store")
def test_run_smoke_end_to_end_then_reuse(smoke_store):
    """README's `bench run --method ground_truth --task PickCube --profile smoke`, twice: both
    finish with success per split; the second reuses the demos and the cached labels."""
    from bench.tracking import MlflowTracker, default_tracking_uri

    first, again = smoke_store.stdout[("cotpc", "ground_truth")]
    assert "success %" in first and "unseen" in first and "success %" in again
    t = MlflowTracker(default_tracking_uri(smoke_store.workdir))
    runs = t.search_runs(
        "tags.kind = 'run' and tags.method = 'ground_truth' and tags.policy = 'cotpc'"
    )
    assert len(runs) == 2
    runs = runs.sort_values("start_time")
    last = runs.iloc[-1]
    assert last["status"] == "FINISHED"
    for m in [
        "success_once/seen",
        "success_once/unseen",
        "success_once/seen_ci_low",
        "episodes/unseen",
        "his",
        "time/train_s",
    ]:
        assert f"metrics.{m}" in runs.columns and last[f"metrics.{m}"] == last[f"metrics.{m}"], m
    assert last["metrics.his"] == 0.0  # ground truth vs itself
    assert last["metrics.demos/reused"] == 1.0 and last["metrics.labels/cached"] == 1.0
    assert runs.iloc[0]["metrics.labels/cached"] == 0.0  # the first run labelled them
    assert last["tags.git_commit"] and last["tags.profile"] == "smoke"
    arts = {a.path for a in t.client.list_artifacts(last["run_id"])}
    assert {"labels.json", "config.json", "episodes.csv", "policy.pt"} <= arts
    hist = t.client.get_metric_history(last["run_id"], "train/loss")
    assert len(hist) >= 2


@pytest.mark.sim
def test_label_export(sim_workdir, demo_sets, tmp_path):
    demo_sets("PickCube", 4)
    out = tmp_path / "labels.json"
    bench(
        "label",
        "--method",
        "last_state",
        "--task",
        "PickCube",
        "--profile",
        "smoke",
        "--out",
        str(out),
        workdir=sim_workdir,
    )
    doc = json.loads(out.read_text())
    assert doc["method"] == "last_state" and doc["num_slots"] == 1 and len(doc["labels"]) == 4


@pytest.mark.sim
@pytest.mark.xdist_group("smoke_store")
def test_dt_keys_and_bc_runs_are_finished_tagged_and_reported_beside_cotpc(smoke_store):
    """`bench run --policy dt_keys --method ground_truth` and `--policy bc --method none` on
    PickCube (smoke) finish tagged with their policy; `bench report` on the store shows the
    CoTPC and dt_keys runs of the same (method, task, seed) side by side."""
    from bench.spec import resolve
    from bench.tracking import MlflowTracker, default_tracking_uri

    cells = (("cotpc", "ground_truth"), ("dt_keys", "ground_truth"), ("bc", "none"))
    for policy, method in cells:
        out = smoke_store.stdout[(policy, method)][-1]
        assert "success %" in out and f"policy {policy}" in out
    t = MlflowTracker(default_tracking_uri(smoke_store.workdir))
    runs = t.search_runs("tags.kind = 'run'").sort_values("start_time")
    ids = {}
    for policy, method in cells:
        r = runs[(runs["tags.policy"] == policy) & (runs["tags.method"] == method)].iloc[-1]
        ids[policy] = r["run_id"]
        assert r["status"] == "FINISHED" and r["tags.seed"] == "0"
        spec = resolve(method, "PickCube", "smoke", policy=policy)
        assert r["tags.config_id"] == spec.config_id and r["tags.label_id"] == spec.label_id
        arts = {a.path for a in t.client.list_artifacts(r["run_id"])}
        assert {"config.json", "spec.json", "episodes.csv", "policy.pt", "demos.json"} <= arts
        assert ("labels.json" in arts) == (method != "none")
        assert r["metrics.success_once/seen"] == r["metrics.success_once/seen"]  # not NaN
    bc = runs[runs["run_id"] == ids["bc"]].iloc[0]
    assert "metrics.his" not in bc or bc["metrics.his"] != bc["metrics.his"]  # no labels, no HIS
    md = (smoke_store.report / "report.md").read_text()
    section = md[md.index("## Profile `smoke`") :]
    t1 = section[section.index("**Table 1") : section.index("**Across tasks")]
    t7 = section[section.index("**Table 7") : section.index("**Table 8")]
    t8 = section[section.index("**Table 8") : section.index("**Table 9")]
    assert ids["cotpc"] in t1 and ids["dt_keys"] not in t1
    assert ids["dt_keys"] in t8 and "`dt_keys · ground_truth`" in t8
    assert ids["bc"] in t7 and "| `bc` " in t7 and ids["cotpc"] in t7


@pytest.mark.sim
@pytest.mark.parametrize("task", ["PegInsertion", "TurnFaucet"])
def test_smoke_run_on_the_peg_and_faucet_tasks_evaluates_every_split(
    task, sim_workdir, demo_sets, tmp_path
):
    """`bench run --method ground_truth --task <task> --profile smoke` on the two tasks past the
    cubes (issue 27): the run finishes with success and episodes for each of the task's splits
    (TurnFaucet's `unseen_faucet` included), HIS 0 against itself, and key states from the
    task's own predicates. Two of the session's real demos (`--num-demos 2`), in a workdir of
    its own."""
    import shutil

    from bench.tasks import get_task
    from bench.tracking import MlflowTracker, default_tracking_uri

    demo_sets(task, 2)
    wd = tmp_path / "wd"
    shutil.copytree(sim_workdir / "demos", wd / "demos")
    args = ("run", "--method", "ground_truth", "--task", task, "--profile", "smoke")
    out = bench(*args, "--num-demos", "2", workdir=wd)
    splits = get_task(task).splits
    assert all(f"\n{s} " in out.stdout for s in splits), out.stdout[-2000:]
    t = MlflowTracker(default_tracking_uri(wd))
    (run,) = [r for _, r in t.search_runs("tags.kind = 'run'").iterrows()]
    assert run["status"] == "FINISHED" and run["tags.task"] == task
    assert run["metrics.demos/reused"] == 1.0  # the session's demos, not a new set
    for s in splits:
        assert run[f"metrics.episodes/{s}"] == 2, s
        assert 0.0 <= run[f"metrics.success_once/{s}"] <= 1.0, s
    assert run["metrics.his"] == 0.0
    labels = json.loads(Path(t.client.download_artifacts(run["run_id"], "labels.json")).read_text())
    n_keys = len(get_task(task).key_states) + 1  # the predicates' states and the last state
    assert labels["num_slots"] == n_keys and len(labels["labels"]) == 2
