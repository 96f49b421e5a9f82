"""MLflow runs -> one tidy pandas frame (one row per run), plus lazy artifact access.

Reads the names fixed in bench/tracking.py's docstring. The frame has the columns
`run_id, status, start_time, kind, policy, method, task, task_label, profile, seed, config_id,
overrides, variant, git_commit, dirty, stub, data_hash, gt_convention, demo_set` followed by every metric
under its own name (`his`, `success_once/seen`, ...). Everything after `load_runs` is pure pandas, so tables
are tested on hand-made frames too.

Effective configuration (bench/variants.py): `overrides` is the run's canonical overrides JSON
("{}" for none), `variant` its display label ("train.iters=400"; "" for the pure profile), and
`config_id` the hash of (profile, overrides). A run without these tags (logged before they
existed) is a pure-profile run and gets the profile's pure config_id.

Policy (bench/policies/): runs of kind `run` logged before the `policy` tag trained CoTPC and
get `cotpc`; label-only runs train no policy and keep "".
"""

from __future__ import annotations

import functools
import json
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

from bench.archive import SOURCE_TAG
from bench.errors import BenchError
from bench.policies.registry import DEFAULT_POLICY
from bench.spec import spec_version
from bench.tasks import get_task
from bench.variants import parse_overrides_tag, pure_config_id, variant_label

# The tags bench.reproduce.run_keys reads (which cells a run finishes).
RUN_KEY_TAGS = (
    "kind",
    "policy",
    "method",
    "task",
    "profile",
    "seed",
    "config_id",
    "label_id",
    "spec",
)

TAG_COLUMNS = (
    "kind",
    "policy",
    "method",
    "task",
    "task_label",
    "profile",
    "seed",
    "config_id",
    "label_id",
    "spec",
    "overrides",
    "git_commit",
    "git_dirty",
    "data_hash",
    "stub",
    "gt_convention",
    "demo_set",
)
BASE_COLUMNS = (
    "run_id",
    "status",
    "start_time",
    "kind",
    "policy",
    "method",
    "task",
    "task_label",
    "profile",
    "seed",
    "config_id",
    "label_id",
    "spec",
    "overrides",
    "variant",
    "git_commit",
    "dirty",
    "stub",
    "data_hash",
    "gt_convention",
    "demo_set",
)


def canonical_task(name: str) -> str:
    """Paper task name for a tag value (ManiSkill ids accepted); unknown names pass through."""
    try:
        return get_task(name).name
    except BenchError:
        return name


def normalise(raw: pd.DataFrame) -> pd.DataFrame:
    """mlflow.search_runs layout -> the tidy frame described in the module docstring."""
    if raw is None or len(raw) == 0:
        return pd.DataFrame(columns=list(BASE_COLUMNS))
    out = pd.DataFrame({"run_id": raw["run_id"].astype(str)})
    out["status"] = raw["status"].astype(str) if "status" in raw else "FINISHED"
    out["start_time"] = raw["start_time"] if "start_time" in raw else pd.NaT
    for tag in TAG_COLUMNS:
        col = f"tags.{tag}"
        out[tag] = raw[col].fillna("").astype(str) if col in raw else ""
    out["task"] = [canonical_task(t) for t in out["task"]]
    out["policy"] = [
        p or ("" if k == "label" else DEFAULT_POLICY)
        for p, k in zip(out["policy"], out["kind"], strict=True)
    ]
    out["task_label"] = [lbl or t for lbl, t in zip(out["task_label"], out["task"], strict=True)]
    out["dirty"] = out.pop("git_dirty").str.lower().isin(["true", "1", "yes"])
    out["stub"] = out["stub"].str.strip()
    # runs from before the option was added computed HIS with the only convention there was
    out["gt_convention"] = out["gt_convention"].replace("", "cotpc")
    out = _identity_columns(out)
    metrics = {
        c[len("metrics.") :]: pd.to_numeric(raw[c], errors="coerce")
        for c in raw.columns
        if c.startswith("metrics.")
    }
    out = pd.concat(
        [out.reset_index(drop=True), pd.DataFrame(metrics).reset_index(drop=True)], axis=1
    )
    return out[list(BASE_COLUMNS) + sorted(metrics)]


def _identity_columns(out: pd.DataFrame) -> pd.DataFrame:
    """Canonical `overrides`, its `variant` label, `config_id` (pure profile where untagged) and
    `label_id` (the config_id where untagged: before bench/spec.py a label run and a full run
    of the same labels shared it).

    A run of the profile without overrides whose configuration is not the profile's today
    (`spec` runs: its config_id differs from what bench.spec.resolve gives its cell now; or a
    run of the older id scheme beside runs of the current one) is its own variant, `recipe
    <id>`, so an old and a changed recipe never pool into one row."""
    parsed = [parse_overrides_tag(t) for t in out["overrides"]]
    out["overrides"] = [json.dumps(o, sort_keys=True) for o in parsed]
    out["variant"] = [variant_label(o) for o in parsed]
    out["config_id"] = [
        cid or pure_config_id(p, pol or DEFAULT_POLICY)
        for cid, p, pol in zip(out["config_id"], out["profile"], out["policy"], strict=True)
    ]
    out["label_id"] = [
        lid or cid for lid, cid in zip(out["label_id"], out["config_id"], strict=True)
    ]
    out["variant"] = [
        v or _recipe_variant(r) for v, r in zip(out["variant"], out.to_dict("records"), strict=True)
    ]
    tracked = out["kind"].isin(["run", "label"])
    old, new = tracked & (out["spec"] != spec_version()), tracked & (out["spec"] == spec_version())
    if old.any() and new.any():  # ids of two schemes cannot be compared: keep them apart
        out.loc[old, "variant"] = [
            f"{v}, {UNMIGRATED}" if v else UNMIGRATED for v in out.loc[old, "variant"]
        ]
    return out


# The variant of runs whose ids predate bench/spec.py, in a store that also has current ones.
UNMIGRATED = "ids before bench migrate"


def _recipe_variant(run: dict) -> str:
    """'' for a run of the profile's current configuration, else `recipe <config_id>`."""
    if run["kind"] not in ("run", "label") or not run["method"]:
        return ""
    current = current_ids(run["kind"], run["policy"], run["method"], run["task"], run["profile"])
    if current is None or run["spec"] != spec_version():  # unknown names, older ids: no match
        return ""
    key = run["config_id"] if run["kind"] == "run" else run["label_id"]
    return "" if key == current else f"recipe {key[:8]}"


@functools.cache
def current_ids(kind: str, policy: str, method: str, task: str, profile: str) -> str | None:
    """The config_id (kind run) or label_id (kind label) of the profile's own configuration of
    this cell today (bench.spec.resolve), or None where the names no longer resolve."""
    from bench.spec import resolve

    try:
        pol = (policy or DEFAULT_POLICY) if kind == "run" else None
        spec = resolve(method, task, profile, policy=pol, read_demos=False)
    except BenchError:
        return None
    return spec.config_id if kind == "run" else spec.label_id


def select(runs: pd.DataFrame, kinds: tuple[str, ...] = ("run",)) -> tuple[pd.DataFrame, int]:
    """Finished runs of the given kinds, keeping the newest per (policy, method, task, config_id,
    seed).

    Returns (selected, number of older duplicates dropped). A rerun of the same seed and
    configuration replaces the earlier run instead of being counted as a second seed; a run of
    the same seed with other overrides (another config_id) or another policy is another
    configuration, kept.
    """
    df = runs[(runs["status"] == "FINISHED") & runs["kind"].isin(kinds) & (runs["method"] != "")]
    if df.empty:
        return df, 0
    df = df.sort_values("start_time", kind="stable")
    # a label-only run (policy "") shares its configuration with the CoTPC run of the same
    # overrides and seed, as it did before policies were tagged: one supersedes the other
    owner = df["policy"].replace("", DEFAULT_POLICY)
    # the label tables pool by the labels' configuration (a label run and a full run of the
    # same labels are one), the success tables by the whole run's
    ident = "label_id" if "label" in kinds else "config_id"
    key = ["_owner", "method", "task", "profile", ident, "seed"]
    kept = df.assign(_owner=owner).drop_duplicates(key, keep="last").drop(columns="_owner")
    return kept.sort_index(), len(df) - len(kept)


class RunSource:
    """The runs of one tracking store and their artifacts (downloaded once, cached)."""

    def __init__(self, tracking_uri: str, filter_string: str = ""):
        self.tracking_uri = tracking_uri
        self.filter_string = filter_string
        self._tracker: Any = None
        self._cache = Path(tempfile.mkdtemp(prefix="bench-report-"))
        self._json: dict[tuple[str, str], Any] = {}
        self._store_id: dict[str, str] = {}  # archived run id -> the id in this store

    def close(self) -> None:
        """Delete the downloaded artifacts."""
        shutil.rmtree(self._cache, ignore_errors=True)

    def __enter__(self) -> RunSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _store_missing(self) -> bool:
        if self.tracking_uri.startswith("sqlite:///"):
            return not Path(self.tracking_uri[len("sqlite:///") :]).exists()
        return False

    def load(self) -> pd.DataFrame:
        """The tidy run frame; empty when the store does not exist (nothing is created)."""
        if self._store_missing():
            return normalise(pd.DataFrame())
        from bench.tracking import (
            MlflowTracker,  # noqa: PLC0415  (imports mlflow)
            redact,  # noqa: PLC0415
        )

        try:
            self._tracker = MlflowTracker(self.tracking_uri)
            raw = self._tracker.search_runs(self.filter_string)
        except Exception as e:  # bad filter syntax, unreachable server, foreign database
            what = f"filter {self.filter_string!r} on " if self.filter_string else ""
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise BenchError(f"cannot read runs ({what}{redact(self.tracking_uri)}): {msg}") from e
        return normalise(self._archived_ids(raw))

    def _archived_ids(self, raw: pd.DataFrame) -> pd.DataFrame:
        """Runs imported from an archive (bench/archive.py) go by the id they were exported
        with, so a report of an imported store names the runs that its archive files name."""
        col = f"tags.{SOURCE_TAG}"
        if raw is None or col not in raw:
            return raw
        archived = raw[col].fillna("").astype(str)
        self._store_id = {a: r for a, r in zip(archived, raw["run_id"], strict=True) if a}
        raw = raw.copy()
        raw["run_id"] = [a or r for a, r in zip(archived, raw["run_id"], strict=True)]
        return raw

    def artifact(self, run_id: str, name: str) -> Path | None:
        if self._tracker is None:
            return None
        store_id = self._store_id.get(run_id, run_id)
        return self._tracker.download_artifact(store_id, name, self._cache / run_id)

    def labels(self, run_id: str) -> dict | None:
        """labels.json of a run, or None."""
        key = (run_id, "labels.json")
        if key not in self._json:
            p = self.artifact(run_id, "labels.json")
            self._json[key] = json.loads(p.read_text()) if p else None
        return self._json[key]

    def episodes(self, run_id: str) -> pd.DataFrame | None:
        """episodes.csv of a run (split, seed, success_once, success_at_end, steps), or None."""
        p = self.artifact(run_id, "episodes.csv")
        return pd.read_csv(p) if p else None


def fill_episode_counts(runs: pd.DataFrame, source: RunSource) -> pd.DataFrame:
    """Runs of kind `run` lacking `episodes/<split>` for a split with a success metric, or lacking
    success metrics altogether, get `success_once/<split>` and `episodes/<split>` from episodes.csv."""
    runs = runs.copy()
    success_cols = [
        c
        for c in runs.columns
        if re.fullmatch(r"success_once/[^/]+", c) and not c.endswith(("_ci_low", "_ci_high"))
    ]
    for i, r in runs.iterrows():
        if r["kind"] != "run" or r["status"] != "FINISHED":
            continue
        have = [c.split("/", 1)[1] for c in success_cols if pd.notna(r[c])]
        if have and all(pd.notna(r.get(f"episodes/{s}")) for s in have):
            continue
        eps = source.episodes(r["run_id"])
        if eps is None or not {"split", "success_once"} <= set(eps.columns):
            continue
        for split, g in eps.groupby("split"):
            for col in (f"episodes/{split}", f"success_once/{split}"):
                if col not in runs:
                    runs[col] = float("nan")
            runs.loc[i, f"episodes/{split}"] = float(len(g))
            runs.loc[i, f"success_once/{split}"] = float(g["success_once"].astype(float).mean())
    return runs
