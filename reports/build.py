"""`bench report`: MLflow runs -> report.md + figures/*.png. Reads runs only; trains and evaluates nothing.

One section per profile (paper, quick, smoke, then others), since budgets are not comparable:
Table 1 success, across-task IQM, Table 2 HIS (controls, the labeller registry's `control=True`
entries, as tagged rows last), Tables 2b-2c key-state precision and HIS at matched K, Tables 3-4 ablations (the registry's `ablation_of` presets beside
their method), Table 5 activated concepts, Table 7 key-state-free policies beside CoTPC, Table 8
Decision Transformer variants, Table 9 per-concept rates, figures, and the per-key HIS delay
appendix. Success tables use runs of kind `run`; HIS and concept tables also use label-only runs
(kind `label`).

Policies (bench/policies/): runs group by (policy, method, task, profile, config_id, seed).
Tables 1, 3, the IQM and the figures are CoTPC's, as the paper's; the labeller tables (HIS,
concepts) read label-only and CoTPC runs (another policy's run of a labeller carries the same
labels); Tables 7 and 8 hold the other policies.

Within a profile, runs are grouped by effective configuration (`config_id`, bench/variants.py):
the profile's own runs are the table rows `method`; runs with `--set`/`--train` overrides are
variants, shown as their own marked rows `method [overrides]` (reports/tables.py), listed in
each caption and in a line at the top of the section, and left out of the figures. The newest
run supersedes an older one only for the same (method, task, config_id, seed).
"""

from __future__ import annotations

import datetime as _dt
import re
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bench.io import atomic_write_text
from bench.profiles import PROFILES
from bench.spec import spec_version
from bench.tasks import Task
from bench.tracking import redact
from bench.types import Trajectory
from reports import figures, tables
from reports.reference import PAPER_LABEL, Reference, load_reference
from reports.runs import RunSource, fill_episode_counts, select
from reports.tables import COTPC, N_BOOT, PAPER_DT, Items, Table, split_columns


def profile_order(profiles) -> list[str]:
    """Registered profiles from the largest budget down (paper, ..., smoke), then others."""
    known = list(reversed(list(PROFILES)))
    present = set(profiles)
    return [p for p in known if p in present] + sorted(present - set(known))


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s) or "none"


def _figure_md(path: Path, out_dir: Path, alt: str) -> str:
    return f"![{alt}]({path.relative_to(out_dir).as_posix()})"


def _labels_per_method(sub: pd.DataFrame, source: RunSource, ref: Reference) -> dict[str, dict]:
    """method -> labels.json of its lowest-seed profile run (no variant) that has one."""
    sub = sub[sub["variant"] == ""]
    per_method = {}
    for m in tables.method_order(set(sub["method"]), ref):
        g = sub[sub["method"] == m].sort_values("seed", key=lambda s: s.map(tables.seed_key))
        for rid in g["run_id"]:
            labels = source.labels(rid)
            if labels and labels.get("labels"):
                per_method[m] = labels
                break
    return per_method


def _timelines(
    his_runs: pd.DataFrame,
    per_task: Mapping[str, dict[str, dict]],
    fig_dir: Path,
    out_dir: Path,
    max_traj: int = 3,
) -> list[str]:
    """One key-state timeline figure per task: the lowest-seed run of each method with labels.json."""
    out = []
    for task, per_method in per_task.items():
        label = his_runs.loc[his_runs["task"] == task, "task_label"].iloc[-1] or task
        p = figures.keystate_timeline(
            label, per_method, fig_dir / f"timeline_{_slug(task)}.png", max_traj
        )
        out.append(_figure_md(p, out_dir, f"key-state timeline {task}"))
    return out


GT_ROW = "ground-truth key states"  # the strips' first row (from labels.json, not a method)


def _strips(
    his_runs: pd.DataFrame,
    per_task: Mapping[str, dict[str, dict]],
    fig_dir: Path,
    out_dir: Path,
    workdir: Path | None,
) -> tuple[list[str], list[str]]:
    """Rendered key-state frames of one demo per task (needs the workdir's demos and a renderer).

    Returns (figure lines, notes on what was skipped). The demo is the lowest seed labelled by
    the first method; frames come from its stored env states (bench.render.figure_renderer).
    """
    if workdir is None:
        return [], []
    from bench.errors import BenchError  # noqa: PLC0415
    from bench.tasks import get_task  # noqa: PLC0415

    out: list[str] = []
    notes: list[str] = []
    for task, per_method in per_task.items():
        seed = min(int(k) for k in next(iter(per_method.values()))["labels"])
        try:
            traj = _demo_with_env_states(get_task(task), seed, workdir)
            frames, gt = strip_frames(get_task(task), traj, per_method)
        except (BenchError, RuntimeError) as e:
            notes.append(f"{task}: frames could not be rendered ({str(e).splitlines()[0]})")
            continue
        label = his_runs.loc[his_runs["task"] == task, "task_label"].iloc[-1] or task
        p = figures.keyframe_strip(label, seed, frames, fig_dir / f"frames_{_slug(task)}.png", gt)
        out.append(_figure_md(p, out_dir, f"key-state frames {task}"))
    return out, notes


def _demo_with_env_states(task: Task, seed: int, workdir: Path) -> Trajectory:
    """Demo `seed` of `task` with its env states, from the first demo file under the workdir
    that has it (unreadable files are passed over); BenchError when none has."""
    from bench.data import load_demos  # noqa: PLC0415
    from bench.demos import existing_demo_sets  # noqa: PLC0415
    from bench.errors import BenchError  # noqa: PLC0415

    unreadable = []
    for f in existing_demo_sets(task, workdir):
        try:
            traj = next((t for t in load_demos(f, env_states=True) if t.seed == seed), None)
        except BenchError as e:
            unreadable.append(str(e))
            continue
        if traj is not None:
            return traj
    raise BenchError(
        f"no demo file with seed {seed} under {workdir}/demos"
        + "".join(f"; {e}" for e in unreadable)
    )


def strip_frames(
    task: Task, traj: Trajectory, per_method: Mapping[str, dict]
) -> tuple[dict[str, list[tuple[int, np.ndarray]]], list[int]]:
    """({row: [(index, image)]}, ground-truth indices) for one demo: a first row with the
    ground-truth key states from the runs' labels.json, then each method's key states.

    Every index is rendered once (bench.render.figure_renderer: ManiSkill's human render camera
    at the task's figure view, 256 px, cropped to the workspace).
    """
    from bench.render import figure_renderer  # noqa: PLC0415

    seed, n = str(traj.seed), traj.num_obs
    gt_lists = [
        d["ground_truth"][seed] for d in per_method.values() if seed in d.get("ground_truth", {})
    ]
    gt = sorted({int(k) for k in (gt_lists[0] if gt_lists else []) if 0 <= int(k) < n})
    rows = {GT_ROW: gt} if gt else {}
    for m, d in per_method.items():
        rows[m] = sorted({int(k) for k in d["labels"].get(seed, []) if 0 <= int(k) < n})
    wanted = sorted(set().union(*rows.values()))
    if not wanted:
        return {}, gt
    with figure_renderer(task) as renderer:
        images = dict(zip(wanted, renderer.render(traj, wanted), strict=True))
    return {m: [(t, images[t]) for t in keys] for m, keys in rows.items()}, gt


def _scored_labels(d: dict | None):
    """labels.json -> (trajectory seeds, predicted keys, ground-truth keys, final observations
    or None where the artifact has no lengths); None when it lacks labels or ground truth."""
    if not d or not d.get("labels") or not d.get("ground_truth"):
        return None
    seeds = [s for s in d["labels"] if s in d["ground_truth"]]
    lengths = d.get("lengths", {})
    lasts = [int(lengths[s]) - 1 for s in seeds] if all(s in lengths for s in seeds) else None
    preds = [np.asarray(d["labels"][s]) for s in seeds]
    return seeds, preds, [np.asarray(d["ground_truth"][s]) for s in seeds], lasts


def his_items(his_runs: pd.DataFrame, source: RunSource) -> dict[str, tuple[list[str], np.ndarray]]:
    """run_id -> (demo seeds, per-trajectory HIS) recomputed from the run's labels.json
    (bench.metrics.his)."""
    from bench.metrics import his  # noqa: PLC0415

    out = {}
    for rid in his_runs.loc[his_runs["his"].notna(), "run_id"] if "his" in his_runs else []:
        scored = _scored_labels(source.labels(rid))
        if scored is None:
            continue
        seeds, preds, gts, lasts = scored
        try:
            res = his(preds, gts, lasts)
        except (ValueError, TypeError, IndexError):  # malformed artifact: interval over runs
            continue
        out[rid] = (seeds, res.per_traj)
    return out


def per_traj_his(his_runs: pd.DataFrame, source: RunSource) -> dict[str, np.ndarray]:
    """run_id -> per-trajectory HIS (his_items without the demo seeds)."""
    return {rid: v for rid, (_, v) in his_items(his_runs, source).items()}


def episode_items(runs: pd.DataFrame, source: RunSource) -> dict[tuple[str, str], Items]:
    """(run_id, split) -> (environment seeds, 0/1 success per episode) from episodes.csv; where
    a run has none, unnamed items rebuilt from its success_once/<split> and episodes/<split>."""
    out: dict[tuple[str, str], Items] = {}
    splits = split_columns(runs)
    for _, row in runs.iterrows():
        eps = source.episodes(row["run_id"])
        if eps is not None and {"split", "seed", "success_once"} <= set(eps.columns):
            for split, g in eps.groupby("split"):
                out[(row["run_id"], str(split))] = (
                    [str(s) for s in g["seed"]],
                    g["success_once"].astype(float).to_numpy(),
                )
            continue
        for split in splits:
            p, n = row.get(f"success_once/{split}"), row.get(f"episodes/{split}")
            if pd.notna(p) and pd.notna(n) and n > 0:
                k = int(round(float(p) * float(n)))
                out[(row["run_id"], split)] = (None, np.r_[np.ones(k), np.zeros(int(n) - k)])
    return out


def per_traj_keys(his_runs: pd.DataFrame, source: RunSource) -> dict[str, dict[str, np.ndarray]]:
    """run_id -> {metric: per-trajectory values} recomputed from the run's labels.json: `his`
    and bench.metrics.key_state_metrics' `keys/...` (matched-K controls seeded by the run's
    `seed` tag, as the pipeline seeds them), for Tables 2b/2c's intervals and for runs logged
    before those metrics existed. Runs without labels.json, lengths or an integer seed are left
    out (their cells fall back to the logged metrics, intervals over runs)."""
    from bench.metrics import his, key_state_metrics  # noqa: PLC0415

    out = {}
    for rid, seed in zip(his_runs["run_id"], his_runs["seed"], strict=True):
        scored = _scored_labels(source.labels(rid))
        if scored is None or scored[3] is None or not str(seed).isdigit():
            continue
        seeds, preds, gts, lasts = scored
        try:
            arrays = key_state_metrics(preds, gts, lasts, [int(s) for s in seeds], int(seed))
            arrays["his"] = his(preds, gts, lasts).per_traj
        except (ValueError, TypeError, IndexError):  # malformed artifact
            continue
        out[rid] = arrays
    return out


def _variants_note(runs: pd.DataFrame) -> str:
    """One sentence: which variants (runs with overrides) this section shows as marked rows."""
    var = runs[runs["variant"] != ""]
    if var.empty:
        return "No variants: every row is the profile's own configuration (no overrides)."
    rows = [
        m if p in (COTPC, "") else tables.policy_row(p, m)
        for p, m in zip(var["policy"], var["method"], strict=True)
    ]
    names = sorted({tables.row_label(r, v) for r, v in zip(rows, var["variant"], strict=True)})
    return (
        f"{len(names)} variant row(s) with overrides of the profile, each its own configuration, "
        f"never pooled into the profile's rows or figures: {', '.join(names)}."
    )


@dataclass
class _Runs:
    """A profile's runs as the section's tables read them (reports.runs.select)."""

    run: pd.DataFrame  # kind `run`, newest per (policy, method, task, config_id, seed)
    his: pd.DataFrame  # kinds `run` and `label` of CoTPC or no policy: the labeller tables
    cotpc: pd.DataFrame  # CoTPC's runs of kind `run`
    notes: str  # the section's opening line: runs left out, superseded, variants


def _select(runs: pd.DataFrame) -> _Runs:
    not_finished = runs[(runs["status"] != "FINISHED") & runs["kind"].isin(["run", "label"])]
    run_runs, dup_r = select(runs, ("run",))
    his_runs, dup_h = select(runs, ("run", "label"))
    notes = []
    if len(not_finished):
        notes.append(
            f"{len(not_finished)} run(s) not FINISHED are left out: {' '.join(not_finished['run_id'])}."
        )
    if dup_r or dup_h:
        notes.append(
            f"{max(dup_r, dup_h)} older run(s) of an already-run (policy, method, task, "
            "configuration, seed) are superseded by the newest."
        )
    tracked = runs[runs["kind"].isin(["run", "label"])]
    old = int((tracked["spec"] != spec_version()).sum()) if "spec" in tracked else 0
    if old:
        notes.append(
            f"{old} run(s) carry ids from before resolved run specs (`bench migrate` gives them "
            "theirs); until then they pool only with one another."
        )
    notes.append(_variants_note(pd.concat([his_runs, run_runs]).drop_duplicates("run_id")))
    return _Runs(
        run_runs,
        his_runs[his_runs["policy"].isin([COTPC, ""])],
        run_runs[run_runs["policy"] == COTPC],
        " ".join(notes),
    )


def _tables(
    r: _Runs, source: RunSource, ref: Reference, n_boot: int
) -> tuple[list[Table], dict[str, pd.DataFrame]]:
    """Tables 1-5 (2b, 2c: key-state precision beside HIS), 7-9 and the IQM in report order, and the cells the figures plot
    ({"success": Tables 1 and 3, "his": Table 2}, the profile's own runs only)."""
    t1, cells1 = tables.success_table(
        r.cotpc,
        ref,
        "Table 1 — Success rate (%)",
        ("main",),
        exclude=(*tables.ablations(), PAPER_DT),
        n_boot=n_boot,
        note="CoTPC with each labeller (the paper's Decision Transformer row: Tables 7, 8).",
    )
    iq = tables.iqm_tables(
        r.cotpc, ref, "Across tasks — interquartile mean of success (%)", n_boot=n_boot
    )
    keyed = his_items(r.his, source)
    items = {rid: v for rid, (_, v) in keyed.items()}
    main_runs = r.cotpc[~r.cotpc["method"].isin([*tables.ablations(), PAPER_DT])]
    c1 = tables.success_comparisons(
        main_runs,
        episode_items(main_runs, source),
        ref,
        "Table 1 — paired comparisons of success with the control and ground truth",
        n_boot,
    )
    his_main = r.his[~r.his["method"].isin(tables.ablations())]
    c2 = tables.his_comparisons(
        his_main,
        {(rid, ""): v for rid, v in keyed.items()},
        ref,
        "Table 2 — paired comparisons of HIS with the control and ground truth",
        n_boot,
    )
    t2, cells2 = tables.his_table(
        r.his,
        ref,
        "Table 2 — HIS",
        "main",
        exclude=tables.ablations(),
        n_boot=n_boot,
        per_traj=items,
    )
    t2bc = tables.keys_tables(
        r.his,
        ref,
        "2",
        exclude=tables.ablations(),
        n_boot=n_boot,
        per_traj=per_traj_keys(r.his, source),
    )
    t3, cells3 = tables.success_table(
        r.cotpc,
        ref,
        "Table 3 — Ablations: success rate (%)",
        ("ablation", "main"),
        methods=tables.ablation_rows(),
        n_boot=n_boot,
    )
    t4, _ = tables.his_table(
        r.his,
        ref,
        "Table 4 — Ablations: HIS",
        "ablation",
        methods=tables.ablation_rows(),
        n_boot=n_boot,
        per_traj=items,
    )
    t5 = tables.concepts_table(r.his, ref, "Table 5 — Activated concepts", n_boot=n_boot)
    t7 = tables.baselines_table(
        r.run, ref, "Table 7 — Policies without key states beside CoTPC: seen success (%)", n_boot
    )
    t8 = tables.dt_table(
        r.run, ref, "Table 8 — Decision Transformer with and without key states (%)", n_boot
    )
    t9 = tables.concept_rates_table(r.his, ref, "Table 9 — Per-concept activation rate (%)")
    cells1, cells3, cells2 = (c[c["variant"] == ""] for c in (cells1, cells3, cells2))
    success = pd.concat(
        [cells1, cells3[~cells3["method"].isin(cells1["method"])]], ignore_index=True
    )
    return [t1, c1, *iq, t2, c2, *t2bc, t3, t4, t5, t7, t8, t9], {"success": success, "his": cells2}


def _figures(
    runs: pd.DataFrame,
    r: _Runs,
    cells: dict[str, pd.DataFrame],
    source: RunSource,
    ref: Reference,
    fig_dir: Path,
    out_dir: Path,
    workdir: Path | None,
) -> str:
    """The section's figures (success and HIS bars, timelines, frame strips) and their caption."""
    figs = []
    labels = tables.task_labels(runs)
    if len(cells["success"]):
        order = tables.method_order(set(cells["success"]["method"]), ref)
        where = ref.success_for(("main", "ablation"))
        p = figures.success_bars(cells["success"], fig_dir / "success.png", where, labels, order)
        figs.append(_figure_md(p, out_dir, "success rates"))
    if len(cells["his"]):
        order = tables.method_order(set(cells["his"]["method"]), ref)
        p = figures.his_bars(cells["his"], fig_dir / "his.png", ref.his_for("main"), labels, order)
        figs.append(_figure_md(p, out_dir, "HIS"))
    per_task = {  # task -> method -> labels.json, read once for timelines and frame strips
        t: d
        for t in tables.task_order(r.his, ref)
        if (d := _labels_per_method(r.his[r.his["task"] == t], source, ref))
    }
    figs += _timelines(r.his, per_task, fig_dir, out_dir)
    strips, skipped = _strips(r.his, per_task, fig_dir, out_dir, workdir)
    figs += strips
    shown = (
        "\n\n".join(figs) + "\n" if figs else "_No figures: no runs with success, HIS or labels._\n"
    )
    return "\n".join(["### Figures\n", shown, _figures_caption(bool(strips), skipped)])


def _figures_caption(strips: bool, skipped: list[str]) -> str:
    return (
        "Figures show the profile's own runs only, no variants. Success bars: 95 % intervals as "
        f"in Table 1; black diamonds are the {PAPER_LABEL} values. Timelines: the lowest-seed "
        "run per method; black triangles are "
        "ground-truth key states, dots the method's predicted key states."
        + (
            " Frames: one demo's key states per method under a first row of its ground-truth "
            "key states; outlined frames are at a ground-truth key state, others give the "
            "steps to the nearest one. Rendered from the demo's stored env states by ManiSkill's "
            "human render camera at the task's figure view (bench/tasks.py), cropped to the "
            "workspace."
            if strips
            else ""
        )
        + (f" Frame strips skipped — {'; '.join(skipped)}." if skipped else "")
        + "\n"
    )


def _section(
    runs: pd.DataFrame,
    profile: str,
    source: RunSource,
    ref: Reference,
    out_dir: Path,
    n_boot: int,
    workdir: Path | None = None,
) -> str:
    """One profile's section: notes, the tables, the figures, the per-key HIS appendix."""
    r = _select(runs)
    tabs, cells = _tables(r, source, ref, n_boot)
    tk = tables.his_keys_table(r.his, ref, "Appendix — HIS delay per ground-truth key state")
    fig_dir = out_dir / "figures" / _slug(profile)
    parts = [f"## Profile `{profile or '(none)'}`\n", r.notes + "\n"]
    parts += [t.markdown() for t in tabs]
    parts.append(_figures(runs, r, cells, source, ref, fig_dir, out_dir, workdir))
    parts += ["### Appendix\n", tk.markdown()]
    return "\n".join(parts)


def _header(tracking_uri: str, filter_string: str, n: int) -> str:
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    flt = f", filter `{filter_string}`" if filter_string else ""
    return (
        f"# keystate-bench report\n\nGenerated {now} from `{redact(tracking_uri)}`{flt}: {n} run(s). "
        "Every number of ours is computed from tracked MLflow runs by `reports/`; rows "
        f"labelled *{PAPER_LABEL}* are the InfoCon paper's own values (ICLR 2024, ManiSkill2, "
        "its GPU training budgets), shown for comparison only. Marks: "
        f"{tables.STUB_MARK} a stub component was used, {tables.DIRTY_MARK} the run's working tree "
        f"had uncommitted changes, {tables.DATA_MARK} a demo set other than the table's majority "
        f"for that task (captions name every set); {tables.DASH} no value. Rows tagged "
        f"{tables.CONTROL_TAG} are controls (bench.labelling `control=True`: key states chosen "
        "without looking at the demonstration), listed last in every table. A row `method` holds "
        "only the profile's own runs; a row `method` [k=v, …] is a variant, runs with those "
        "overrides (`--set` labeller.k, `--train` train.k, run options run.k), pooled only with "
        "runs of the same configuration (config_id) and never compared with the paper.\n"
    )


def build_report(
    tracking_uri: str,
    out_dir: Path,
    filter_string: str = "",
    n_boot: int = N_BOOT,
    reference: Reference | None = None,
    workdir: Path | None = None,
) -> Path:
    """Write `out_dir/report.md` (and `out_dir/figures/`) from the runs in `tracking_uri`; return its path.

    `filter_string` is an MLflow search filter (e.g. "tags.profile = 'quick'"). An empty or missing
    store gives a report that says there are no runs. With `workdir`, its demos are rendered
    into key-state frame strips (skipped, with a note, where that is impossible).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if (out_dir / "report.md").exists():  # a previous report: its figures may be stale
        shutil.rmtree(out_dir / "figures", ignore_errors=True)
    ref = reference or load_reference()
    with RunSource(tracking_uri, filter_string) as source:
        runs = source.load()
        runs = runs[runs["kind"].isin(["run", "label"])] if len(runs) else runs
        text = [_header(tracking_uri, filter_string, len(runs))]
        if runs.empty:
            text.append(
                "**No runs found.** Run e.g. `bench run --method ground_truth --task PickCube "
                "--profile smoke` first, then `bench report` again.\n"
            )
        else:
            runs = fill_episode_counts(runs, source)
            finished = set(runs.loc[runs["status"] == "FINISHED", "profile"])
            orphans = runs[~runs["profile"].isin(finished)]  # e.g. killed before tagging
            if len(orphans):
                text.append(
                    f"{len(orphans)} run(s) that never finished and belong to no profile with "
                    f"finished runs are left out: {' '.join(orphans['run_id'])}.\n"
                )
            for profile in profile_order(finished):
                sub = runs[runs["profile"] == profile]
                text.append(_section(sub, profile, source, ref, out_dir, n_boot, workdir))
    path = out_dir / "report.md"
    atomic_write_text(path, "\n".join(text))
    return path


# Keep Table importable from here for callers composing their own reports.
__all__ = ["Table", "build_report", "profile_order"]
