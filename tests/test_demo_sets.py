"""Pinned demo sets (issue 17): manifests, seed selection, mismatch reporting, shared files.

No simulator: generation is replaced by synthetic attempts, files by bench.demos.write_demos.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import bench.demos as demos
import bench.manifest as manifest
from bench.data import load_demos, seed_ranges, set_hash, traj_hashes
from bench.errors import BenchError
from bench.manifest import Manifest, Pin, compare, read_manifest, select_seeds, write_manifest
from bench.profiles import get_profile
from bench.tasks import get_task

ROOT = Path(__file__).resolve().parent.parent
PICK = get_task("PickCube")


def _episode(seed: int, T: int = 6) -> demos.Episode:
    rng = np.random.default_rng(seed)
    return demos.Episode(
        seed=seed,
        obs=rng.normal(size=(T + 1, PICK.obs_dim)).astype(np.float32),
        actions=np.full((T, 8), seed, np.float32),
        flags={"is_grasped": np.arange(T + 1) >= 2},
        env_states={"actors": {"cube": np.zeros((T + 1, 13), np.float32)}},
        success=np.ones(T, bool),
        plan_steps=T,
    )


def _manifest(seeds: list[int]) -> Manifest:
    """A PickCube manifest pinning `seeds`, with the hashes of `_episode(seed)`."""
    from bench.types import Trajectory

    trajs = [
        Trajectory(e.obs, e.actions, e.seed, "PickCube", e.flags) for e in map(_episode, seeds)
    ]
    return Manifest("PickCube", len(seeds), seeds, traj_hashes(trajs), PICK.solver_version)


@pytest.fixture
def mdir(tmp_path, monkeypatch) -> Path:
    """An empty manifest folder in place of reports/reference/demos."""
    d = tmp_path / "manifests"
    d.mkdir()
    monkeypatch.setattr(manifest, "MANIFEST_DIR", d)
    return d


@pytest.fixture
def fake_sim(monkeypatch):
    """Replace simulation: every seed succeeds with _episode(seed) except those in `fail`."""
    fail: set[int] = set()
    tried: list[int] = []

    def attempts(task, workers, batch, split="seen", reset_only=False, seeds=None):
        for s in seeds:
            tried.append(s)
            ok = s not in fail
            yield demos.Attempt(s, "ok" if ok else "plan_failed", _episode(s) if ok else None)

    monkeypatch.setattr(demos, "_attempts", attempts)
    return fail, tried


# -- manifests --------------------------------------------------------------------------------


def test_manifest_round_trip_and_tamper_check(mdir):
    m = _manifest([3, 5, 7])
    path = write_manifest(m)
    assert path == mdir / "PickCube-n3.json"
    back = read_manifest(path)
    assert back == m and back.set_hash == set_hash(m.hashes)
    doc = json.loads(path.read_text())
    doc["hashes"]["5"] = "0" * 16  # edited by hand: the set hash no longer fits
    path.write_text(json.dumps(doc))
    with pytest.raises(BenchError, match="set_hash"):
        read_manifest(path)
    path.write_text("{not json")
    with pytest.raises(BenchError, match="not a demo seed manifest"):
        read_manifest(path)


def test_committed_manifests_are_nested_and_readable():
    """The reference manifests: readable, and each n100 is the n300's first 100 seeds."""
    for task in ("PickCube", "StackCube"):
        d = ROOT / "reports" / "reference" / "demos"
        small, big = read_manifest(d / f"{task}-n100.json"), read_manifest(d / f"{task}-n300.json")
        assert small.seeds == big.seeds[:100]
        assert all(small.hashes[s] == big.hashes[s] for s in small.seeds)
    stack = read_manifest(ROOT / "reports/reference/demos/StackCube-n100.json")
    assert 30 not in stack.seeds  # the reference machine's plan of seed 30 failed


def test_pin_for_nested_and_beyond_the_largest(mdir):
    write_manifest(_manifest([0, 2, 3, 5]))
    write_manifest(_manifest([0, 2]))
    small = manifest.pin_for(PICK, 1)
    assert small.manifest == "PickCube-n2" and small.seeds == [0] and small.extra == 0
    assert manifest.pin_for(PICK, 3).seeds == [0, 2, 3]  # cut from n4: nested, pinned too
    beyond = manifest.pin_for(PICK, 6)
    assert beyond.seeds == [0, 2, 3, 5] and beyond.extra == 2 and beyond.num == 6
    assert manifest.pin_for(get_task("StackCube"), 3, mdir) is None


def test_select_seeds():
    pin = Pin("m", [0, 2, 3], {})
    assert select_seeds([0, 1, 2, 3, 4], [], None, 3) == ([0, 1, 2], [])  # no pin: prefix
    assert select_seeds([0, 1, 2, 3, 4], [], pin, 3) == ([0, 2, 3], [])
    assert select_seeds([0, 3, 4], [], pin, 3) == ([0, 3], [2])  # 2 failed where it was made
    assert select_seeds([0, 2], [], pin, 3) is None  # stops before pinned seed 3: cannot tell
    assert select_seeds([0, 2], [3], pin, 3) == ([0, 2], [3])  # 3 recorded as failed
    tail = Pin("m", [0, 2], {}, extra=2)
    assert select_seeds([0, 1, 2, 5, 6, 9], [], tail, 4) == ([0, 2, 5, 6], [])
    assert select_seeds([0, 2, 5], [], tail, 4) is None  # too few after the manifest


def test_compare_reports_missing_and_differing_seeds():
    pin = Pin("PickCube-n4", [0, 1, 2, 3], {0: "a", 1: "b", 2: "c", 3: "d"})
    m = compare({0: "a", 1: "X", 3: "d", 9: "z"}, pin)
    assert (m.pinned, m.kept, m.exact, m.missing, m.differ) == (4, 3, 2, [2], [1])
    assert "3/4 pinned seeds kept, 2/4 trajectories match its hashes exactly" in m.summary()
    assert "differ: seeds 1" in m.summary()
    assert seed_ranges([0, 1, 2, 5, 7, 8]) == "0-2,5,7-8"


# -- ensure_demos with a manifest ---------------------------------------------------------------


def test_pinned_seed_that_fails_is_named_not_replaced(mdir, fake_sim, tmp_path, capsys):
    fail, tried = fake_sim
    write_manifest(_manifest([3, 5, 7]))
    fail.add(5)
    with pytest.raises(BenchError, match=r"seed\(s\) 5 failed here.*--strict"):
        demos.ensure_demos(PICK, 3, tmp_path / "wd", progress=False, strict=True)
    assert not (tmp_path / "wd").exists() or not list((tmp_path / "wd").rglob("*.h5"))

    info = demos.ensure_demos(PICK, 3, tmp_path / "wd", progress=False)
    err = capsys.readouterr().err
    assert "PickCube-n3 seed(s) 5 failed here" in err and "replaces none" in err
    assert info.missing == [5] and info.kept == 2
    assert [t.seed for t in load_demos(info.path)] == [3, 7]  # not 3, 7, 8
    assert 8 not in tried
    ident = demos.read_identity(info.path)
    assert ident["failed_seeds"] == [5] and ident["manifest"] == "PickCube-n3"
    assert set(ident["generator"]) == {"mani_skill", "sapien", "mplib", "sim_backend"}

    del tried[:]
    again = demos.ensure_demos(PICK, 3, tmp_path / "wd", progress=False)  # reused, warned again
    assert again.reused and again.missing == [5] and not tried
    assert "seed(s) 5 failed here" in capsys.readouterr().err
    small = demos.ensure_demos(PICK, 2, tmp_path / "wd", progress=False)  # cut, pinned: [3, 5]
    assert small.reused and [t.seed for t in load_demos(small.path)] == [3] and not tried

    ident = demos.describe_set(PICK, info.path, load_demos(info.path))
    assert ident.match.exact == 2 and ident.match.missing == [5]
    tags = ident.tags()
    assert tags["demo_manifest_match"] == "2/3" and tags["demo_missing_seeds"] == "5"
    assert tags["demo_seeds"] == "3,7" and tags["demo_set"] == "PickCube-n3"


def test_unpinned_set_is_regenerated_from_the_manifest(mdir, fake_sim, tmp_path):
    """A set made by the seed search on a machine where a pinned seed fails holds a later seed
    instead; it is not reused for the pinned set."""
    fail, tried = fake_sim
    wd = tmp_path / "wd"
    fail.add(1)
    old = demos.ensure_demos(PICK, 3, wd, progress=False)  # no manifest yet: 0, 2, 3
    assert [t.seed for t in load_demos(old.path)] == [0, 2, 3]
    write_manifest(_manifest([0, 1, 2]))
    new = demos.ensure_demos(PICK, 3, wd, progress=False)
    assert not new.reused and new.missing == [1]
    assert [t.seed for t in load_demos(new.path)] == [0, 2]


# -- --demos PATH / --out PATH ------------------------------------------------------------------


def _bench(args: list[str], cwd: Path, monkeypatch, capsys) -> tuple[int, str]:
    """`bench ARGS` in this process (bench.cli.main: BenchError -> one line, exit 2) in `cwd`,
    with the workdir at cwd/wd; returns (exit code, stderr)."""
    from bench.cli import main

    monkeypatch.chdir(cwd)
    monkeypatch.setenv("BENCH_HOME", str(cwd / "wd"))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setattr(sys, "argv", ["bench", *args])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main()
    return int(e.value.code or 0), capsys.readouterr().err


def _good_file(tmp_path: Path, task=PICK) -> Path:
    p = tmp_path / "shared" / "demos.h5"
    demos.write_demos(p, task, [_episode(s) for s in (0, 1, 2)], demos.demo_meta(task, 3))
    return p


def test_check_demo_file_accepts_a_good_file(tmp_path):
    trajs = demos.check_demo_file(_good_file(tmp_path), PICK)
    assert [t.seed for t in trajs] == [0, 1, 2]
    with pytest.raises(BenchError, match="not StackCube"):
        demos.check_demo_file(_good_file(tmp_path), get_task("StackCube"))


@pytest.mark.parametrize(
    ("damage", "command", "method"),
    [
        ("truncated", "run", "last_state"),
        ("mismatched", "label", "awe"),
        ("wrong_task", "sweep", "awe"),
    ],
)
def test_bad_demos_file_exit_2_one_line_nothing_written(
    tmp_path, damage, command, method, monkeypatch, capsys
):
    p = _good_file(tmp_path)
    if damage == "truncated":
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    elif damage == "mismatched":  # the .json names an episode the .h5 lacks
        doc = json.loads(p.with_suffix(".json").read_text())
        doc["episodes"][1]["episode_id"] = 7
        p.with_suffix(".json").write_text(json.dumps(doc))
    task = "StackCube" if damage == "wrong_task" else "PickCube"
    args = [command, "--method", method, "--task", task, "--profile", "smoke"]
    code, err = _bench([*args, "--demos", str(p)], tmp_path, monkeypatch, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("error: ") and str(p.with_suffix("")) in lines[0], lines
    assert not (tmp_path / "wd").exists()  # no mlflow.db, no journal, no demos


def test_demos_out_rejects_a_non_h5_path_before_any_work(tmp_path, monkeypatch, capsys):
    args = ["demos", "--task", "PickCube", "--num", "2", "--out", "x.json"]
    code, err = _bench(args, tmp_path, monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "wd").exists()


def test_copy_set_writes_h5_and_json(tmp_path):
    src = _good_file(tmp_path)
    dst = demos.copy_set(src, tmp_path / "out" / "pick.h5")
    assert dst.with_suffix(".json").exists()
    assert [t.seed for t in load_demos(dst)] == [0, 1, 2]


# -- reports: which demo sets a table's cells used ---------------------------------------------


def test_report_names_demo_sets_and_footnotes_the_minority(tmp_path):
    """A temp MLflow store: awe on PickCube with two data hashes (2 runs vs 1), ground_truth on
    one; the caption names both sets, the footnote marks the odd cell (awe, seed 2)."""
    from bench.tracking import MlflowTracker
    from reports.build import build_report
    from reports.tables import DATA_MARK

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tr = MlflowTracker(uri, artifact_root=tmp_path / "mlartifacts")
    for method, seed, dhash in [("awe", 0, "aaaa"), ("awe", 1, "aaaa"), ("awe", 2, "bbbb")] + [
        ("ground_truth", 0, "aaaa")
    ]:
        tags = {"kind": "label", "method": method, "task": "PickCube", "profile": "quick"}
        tags |= {"seed": str(seed), "data_hash": dhash, "demo_set": "PickCube-n100"}
        tags |= {"git_commit": "abc", "git_dirty": "false", "stub": ""}
        rid = tr.start_run(f"{method}-{seed}", tags=tags)
        tr.log_metrics(rid, {"his": 3.0 + seed})
        tr.end_run(rid)
    text = build_report(uri, tmp_path / "report", n_boot=50).read_text()
    table2 = text[text.index("**Table 2") :].split("**Table", 2)[1]
    assert "demo sets (data_hash): PickCube PickCube-n100 `aaaa` (3 runs)" in table2
    assert f"PickCube-n100 `bbbb` (1 run{DATA_MARK})" in table2
    assert (
        f"{DATA_MARK} demo set differs from the table's majority: `awe` · PickCube "
        "(seed 2: `bbbb`, majority `aaaa`)" in table2
    )


def test_one_demo_set_gets_a_caption_but_no_footnote():
    import pandas as pd

    from reports.tables import demo_sets_caption, demo_sets_footnotes

    used = pd.DataFrame(
        {"task": ["A", "A", "B"], "method": ["m", "m", "m"], "seed": ["0", "1", "0"]}
        | {"data_hash": ["h", "h", ""], "demo_set": ["", "", ""]}
    )
    assert (
        demo_sets_caption(used) == "demo sets (data_hash): A `h` (2 runs); B `unrecorded` (1 run)"
    )
    assert demo_sets_footnotes(used) == []


def test_profile_demo_noise_makes_its_own_set_with_no_manifest(mdir, fake_sim, tmp_path):
    """A profile with DART-style demo noise gets a separate set (…-dart<std>.h5, noise in its
    meta) that no manifest pins, beside the clean set of the same size; --demos on it keeps the
    recipe."""
    import dataclasses

    from bench.pipeline import demos_stage
    from bench.profiles import get_profile
    from bench.spec import DemoSetRef

    write_manifest(_manifest([0, 1, 2]))
    clean_p = dataclasses.replace(get_profile("smoke"), num_demos=3)
    noisy_p = dataclasses.replace(clean_p, demo_noise=0.1)
    clean = demos_stage(DemoSetRef.of(PICK, clean_p), tmp_path / "wd", progress=False)
    noisy = demos_stage(DemoSetRef.of(PICK, noisy_p), tmp_path / "wd", progress=False)
    assert clean.identity.match is not None and noisy.identity.match is None
    noisy_path = demos.demo_path(PICK.with_demo_noise(0.1), 3, tmp_path / "wd")
    assert noisy_path.exists() and noisy_path != demos.demo_path(PICK, 3, tmp_path / "wd")
    assert demos.read_meta(noisy_path)["demo_noise"] == 0.1
    ref = DemoSetRef.of(PICK, clean_p, file=noisy_path)
    assert ref.task.demo_noise == 0.1  # the file's recipe, not the profile's
    shared = demos_stage(ref, tmp_path / "wd", progress=False)
    assert shared.identity.match is None


def test_task_demo_noise_reaches_the_generator_and_names_the_set(mdir, monkeypatch, tmp_path):
    """A task's own level for a profile (Task.profile_demo_noise) reaches every demo attempt
    (bench.demos.run_seed) and makes a set of its own: file name, meta and manifest recipe."""
    import dataclasses

    from bench.pipeline import demos_stage
    from bench.profiles import get_profile
    from bench.spec import DemoSetRef

    noises: list[float] = []

    def run_seed(task_name, seed, split="seen", reset_only=False, demo_noise=0.0):
        noises.append(demo_noise)
        return demos.Attempt(seed, "ok", _episode(seed))

    monkeypatch.setattr(demos, "run_seed", run_seed)
    task = dataclasses.replace(PICK, profile_demo_noise={"smoke": 0.03})
    profile = dataclasses.replace(get_profile("smoke"), num_demos=3, demo_noise=0.1)
    stage = demos_stage(DemoSetRef.of(task, profile), tmp_path / "wd", workers=1, progress=False)
    assert noises == [0.03] * 3
    assert stage.identity.path.name == "n3-ms3.0.1-mp-2-dart0.03.h5"
    assert demos.read_meta(stage.identity.path)["demo_noise"] == 0.03
    default = demos_stage(DemoSetRef.of(PICK, profile), tmp_path / "wd", workers=1, progress=False)
    assert default.identity.path.name == "n3-ms3.0.1-mp-2-dart0.1.h5" and noises[3:] == [0.1] * 3


def test_a_noisy_manifest_pins_its_recipe_only(mdir, fake_sim, tmp_path):
    """`<Task>-n<N>-dart<std>.json` (Manifest.demo_noise) pins the sets of that noise level and
    no other; its noise survives the round trip."""
    import dataclasses

    noisy_m = dataclasses.replace(_manifest([0, 1, 2]), demo_noise=0.1)
    path = write_manifest(noisy_m)
    assert path.name == "PickCube-n3-dart0.1.json" and read_manifest(path) == noisy_m
    assert json.loads(path.read_text())["demo_noise"] == 0.1
    assert (
        manifest.pin_for(PICK, 3) is None
        and manifest.pin_for(PICK.with_demo_noise(0.05), 3) is None
    )
    pin = manifest.pin_for(PICK.with_demo_noise(0.1), 3)
    assert pin is not None and pin.manifest == "PickCube-n3-dart0.1" and pin.seeds == [0, 1, 2]
    info = demos.ensure_demos(PICK.with_demo_noise(0.1), 3, tmp_path / "wd", progress=False)
    assert demos.read_identity(info.path)["manifest"] == "PickCube-n3-dart0.1"


def test_the_cpu_sets_in_use_are_pinned_by_data_hash():
    """The PickCube and StackCube `cpu` sets behind reports/example/runs (their runs'
    data_hash) are pinned by the committed dart0.1 manifests; clean sets keep theirs (all
    re-recorded on 2026-12-21 from order-independent demos, bench/demos.py)."""
    pinned = manifest.pinned_data_hashes()
    assert pinned["6ba649fba9c0ecd3"] == "PickCube-n100-dart0.1"
    assert pinned["3a29c6f059118d74"] == "StackCube-n100-dart0.1"
    assert pinned["8223177897f2fdc3"] == "PickCube-n100"
    cpu = get_task("StackCube").with_demo_noise(0.1)
    assert [m.name for m in manifest.task_manifests(cpu)] == ["StackCube-n100-dart0.1"]
    assert read_manifest(ROOT / "reports/reference/demos/StackCube-n100-dart0.1.json").set_hash == (
        "eea4721837400b08"
    )


@pytest.mark.parametrize("task_name", ["PickCube", "StackCube", "TurnFaucet", "PegInsertion"])
def test_every_task_has_a_pinned_cpu_set(task_name):
    """Every task's `cpu` demo recipe (the profile's noise, or the task's own level:
    PegInsertion's clean demos) is pinned at the profile's demo count (issue 27)."""
    cpu = get_profile("cpu")
    task = get_task(task_name).for_profile(cpu)
    assert cpu.num_demos in [m.num for m in manifest.task_manifests(task)]
