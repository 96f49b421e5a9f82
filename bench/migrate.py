"""`bench migrate`: give a store's runs the ids this code computes (bench/spec.py).

A run's `spec` tag names the id scheme and config fields its ids were computed with
(bench.spec.spec_version). Runs with another one — older code, or a config field added since —
get their `config_id` and `label_id` recomputed from what they recorded, and the current `spec`
tag. What it reads:

- a run with spec.json (bench.spec.RunSpec.to_json): that, fields added since at their defaults;
- a full run from before spec.json (kind `run`; also one an earlier `bench migrate` retagged
  from these records, which still has no spec.json): config.json (its profile's contents, labeller
  config, model and trainer configs, seed, privileged_obs) and its `gt_convention` tag; its old
  id (of the profile's *name* and the overrides, bench/variants.py) is kept as `config_id_v1`;
- a label run (kind `label`): labels.json (labeller config, HIS convention) and its
  `num_demos` param; the profile's contents are today's of its name (a label run recorded only
  the name; its labels depend on the demo count and noise, which the name still fixes here).

Idempotent: runs already tagged with the current `spec` are left alone, as are sweep trials
(kind `trial`, `rerun`) and parent runs, which no table cell matches. A run whose records are
missing or no longer resolve (a removed labeller) is counted and left as it was.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.spec import TAG_LABEL_ID, TAG_SPEC, RunSpec, spec_version

KINDS = ("run", "label")


@dataclass
class MigrateReport:
    migrated: int = 0
    current: int = 0  # already tagged with the current scheme
    failed: dict[str, str] = field(default_factory=dict)  # run id -> why

    def summary(self) -> str:
        line = (
            f"{self.migrated} run(s) given resolved ids (spec {spec_version()}), "
            f"{self.current} already had them"
        )
        if self.failed:
            line += f", {len(self.failed)} left as they were:" + "".join(
                f"\n  {rid}: {why}" for rid, why in sorted(self.failed.items())
            )
        return line


def spec_doc(kind: str, tags: dict[str, str], params: dict[str, str], art: dict) -> dict[str, Any]:
    """The RunSpec.to_json document of an older run, from its recorded configuration."""
    from bench.profiles import get_profile

    if kind == "run":
        cfg = art["config.json"]
        profile = cfg["profile"]
        doc = {
            "method": cfg["method"],
            "labeller_config": cfg.get("labeller"),
            "policy": cfg["policy"],
            "model": cfg["model"],
            "train": cfg["train"],
            "seed": cfg["seed"],
            "privileged_obs": bool(cfg.get("privileged_obs", False)),
        }
        num_demos = int(params.get("num_demos") or profile["num_demos"])
    else:
        labels = art["labels.json"]
        profile = get_profile(tags["profile"]).to_dict()
        doc = {
            "method": labels["method"],
            "labeller_config": labels["config"],
            "policy": None,
            "model": None,
            "train": None,
            "seed": int(tags.get("seed", 0)),
            "privileged_obs": tags.get("privileged_obs", "false") == "true",
        }
        num_demos = int(params.get("num_demos") or profile["num_demos"])
    from bench.tasks import get_task

    own = get_task(tags["task"]).profile_demo_noise  # a task's own level under the profile
    return {
        "task": tags["task"],
        "demo_noise": own.get(profile["name"], profile.get("demo_noise", 0.0)),
        "num_demos": num_demos,
        "demos": None,
        "profile": profile,
        "options": {
            "privileged_obs": doc.pop("privileged_obs"),
            "gt_convention": tags.get("gt_convention") or "cotpc",
            "eval_splits": None,
        },
        "overrides": json.loads(tags.get("overrides") or "{}"),
        **doc,
    }


def migrate(tracking_uri: str, dry_run: bool = False) -> MigrateReport:
    """Retag every older run of the store at `tracking_uri` (see the module docstring)."""
    import os

    from mlflow.tracking import MlflowClient

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one per artifact
    client = MlflowClient(tracking_uri=tracking_uri)
    rep = MigrateReport()
    with tempfile.TemporaryDirectory(prefix="bench-migrate-") as tmp:
        for exp in client.search_experiments():
            for run in _all_runs(client, exp.experiment_id):
                tags, rid = run.data.tags, run.info.run_id
                kind = tags.get("kind", "")
                if kind not in KINDS or not tags.get("method"):
                    continue
                if tags.get(TAG_SPEC) == spec_version():
                    rep.current += 1
                    continue
                had_spec = bool(tags.get(TAG_SPEC))
                try:
                    # a run migrated once from its older records has a spec tag and no spec.json
                    own = had_spec and _has_artifact(client, rid, "spec.json")
                    need = "spec.json" if own else "config.json" if kind == "run" else "labels.json"
                    path = client.download_artifacts(rid, need, str(Path(tmp) / rid))
                    art = {need: json.loads(Path(path).read_text())}
                    doc = art[need] if own else spec_doc(kind, tags, run.data.params, art)
                    spec = RunSpec.from_json(doc)
                except Exception as e:  # a missing artifact, a removed labeller, a bad record
                    first = str(e).strip().splitlines()[0][:120] if str(e).strip() else ""
                    rep.failed[rid] = f"{type(e).__name__}: {first}"
                    continue
                new = {
                    "config_id": spec.config_id,
                    TAG_LABEL_ID: spec.label_id,
                    TAG_SPEC: spec_version(),
                }
                if not had_spec:
                    new["config_id_v1"] = tags.get("config_id", "")
                if not dry_run:
                    for k, v in new.items():
                        client.set_tag(rid, k, v)
                rep.migrated += 1
    return rep


def _has_artifact(client: Any, run_id: str, name: str) -> bool:
    return any(a.path == name for a in client.list_artifacts(run_id))


def _all_runs(client: Any, experiment_id: str) -> list:
    out, token = [], None
    while True:
        page = client.search_runs([experiment_id], max_results=1000, page_token=token)
        out.extend(page)
        token = page.token
        if not token:
            return out
