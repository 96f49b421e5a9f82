"""bench/variants.py and the pipeline's tags: what a run changed, and its config_id."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.variants import (
    canonical_overrides,
    config_identity,
    parse_overrides_tag,
    pure_config_id,
    variant_label,
)


def test_overrides_flattened_sorted_canonical():
    flat = canonical_overrides({"train": {"lr": 3e-4, "iters": 400}, "labeller": {"dims": (8, 8)}})
    assert list(flat) == ["labeller.dims", "train.iters", "train.lr"]
    assert flat == {"labeller.dims": [8, 8], "train.iters": 400, "train.lr": 0.0003}


def test_override_equal_to_the_profile_changes_nothing():
    defaults = {"train": {"iters": 1200, "lr": 1e-3}}
    assert canonical_overrides({"train": {"iters": 1200}}, defaults) == {}
    assert canonical_overrides({"train": {"iters": 400}}, defaults) == {"train.iters": 400}
    assert config_identity("quick", {"train": {"iters": 1200}}, defaults)[1] == pure_config_id(
        "quick"
    )


def test_legacy_config_id_depends_on_profile_and_overrides_only():
    """The id of runs before bench/spec.py (kept as config_id_v1 by bench migrate)."""
    a = config_identity("quick", {"labeller": {"k": 1}, "train": {"iters": 400}})
    b = config_identity("quick", {"train": {"iters": 400}, "labeller": {"k": 1}})
    assert a == b  # group and key order do not matter
    assert a[1] != config_identity("smoke", {"labeller": {"k": 1}, "train": {"iters": 400}})[1]
    assert a[1] != config_identity("quick", {"train": {"iters": 400}})[1]
    assert pure_config_id("quick") == config_identity("quick", {"labeller": {}, "train": {}})[1]
    # a new group (e.g. a future --policy) joins the same mapping and the same id
    flat, cid = config_identity("quick", {"train": {"iters": 400}, "policy": {"n_layer": 2}})
    assert flat == {"policy.n_layer": 2, "train.iters": 400} and cid != a[1]


def test_overrides_tag_round_trip_and_label():
    from bench.spec import resolve

    spec = resolve(
        "awe",
        "PickCube",
        "quick",
        overrides={"num_slots": 6},
        train_overrides={"iters": 400},
        policy="cotpc",
    )
    tags = spec.tags()
    assert set(tags) == {"overrides", "config_id", "label_id", "spec"}
    assert tags["overrides"] == '{"labeller.num_slots": 6, "train.iters": 400}'
    parsed = parse_overrides_tag(tags["overrides"])
    assert variant_label(parsed) == "labeller.num_slots=6, train.iters=400"
    assert (
        resolve("awe", "PickCube", "quick").tags()["overrides"] == "{}" and variant_label({}) == ""
    )
    assert parse_overrides_tag("") == {} and parse_overrides_tag("not json") == {}


def test_train_seed_is_not_configuration():
    from bench.policies import get_policy
    from bench.spec import resolve

    def tags(sets=None, train=None, seed=0):
        return resolve(
            "awe",
            "PickCube",
            "quick",
            policy="cotpc",
            overrides=sets,
            train_overrides=train,
            seed=seed,
        ).tags()

    pure = tags()
    assert pure["overrides"] == "{}"
    assert tags(train={"seed": 3}) == pure == tags(seed=5)
    iters = get_policy("cotpc").make_configs("quick")[1].iters
    assert tags({"num_slots": 10}, {"iters": iters}) == pure  # the profile's own values
    t = tags({"num_slots": 6}, {"iters": 400, "seed": 3})
    assert json.loads(t["overrides"]) == {"labeller.num_slots": 6, "train.iters": 400}
    assert t["config_id"] != pure["config_id"] and t["label_id"] != pure["label_id"]
    trained_longer = tags(train={"iters": 400})
    assert trained_longer["label_id"] == pure["label_id"] != trained_longer["config_id"]


def test_run_options_that_change_the_measurement_are_variants():
    """--privileged-obs / --gt-convention runs are never pooled with the profile's cell."""
    from bench.spec import resolve

    pure = resolve("awe", "PickCube", "quick").tags()
    assert resolve("awe", "PickCube", "quick", privileged_obs=False).tags() == pure
    priv = resolve("awe", "PickCube", "quick", privileged_obs=True).tags()
    assert json.loads(priv["overrides"]) == {"run.privileged_obs": True}
    assert priv["config_id"] != pure["config_id"]
    gt = resolve("awe", "PickCube", "quick", gt_convention="infocon").tags()
    assert json.loads(gt["overrides"]) == {"run.gt_convention": "infocon"}
    assert gt["config_id"] != pure["config_id"]


@pytest.mark.parametrize("sets", [{}, {"num_slots": 6}])
def test_run_label_tags_its_overrides(monkeypatch, tmp_path: Path, sets):
    """`bench label --set`: the run's tags name the override and the config_id (no simulator)."""
    from conftest import synthetic_traj

    from bench import pipeline
    from bench.spec import resolve
    from bench.tracking import NullTracker

    trajs = [synthetic_traj(seed=s) for s in range(3)]
    from bench.demos import SetIdentity

    ident = SetIdentity("synthetic", tmp_path / "none.h5", {t.seed: "x" for t in trajs}, {}, None)
    stage = pipeline.DemoStage(trajs, {}, ident)
    monkeypatch.setattr(pipeline, "demos_stage", lambda *a, **k: stage)
    tracker = NullTracker()
    spec = resolve("awe", "PickCube", "quick", overrides=sets)
    out = pipeline.run_label(spec, workdir=tmp_path, tracker=tracker)
    tags = tracker.runs[out.run_id].tags
    assert {k: tags[k] for k in spec.tags()} == spec.tags()
    pure = resolve("awe", "PickCube", "quick")
    assert (tags["config_id"] == pure.config_id) == (not sets)
