"""Runs -> tables: pure functions from the tidy run frame (reports/runs.py) to `Table`s.

Layouts follow the InfoCon paper: rows are methods, columns tasks (x splits). Under every method
that the paper reports, a row "↳ paper (ManiSkill2, GPU budgets)" and a row "↳ ours − paper" sit
beside ours. Absent values render "—". Cells carry the number of runs (seeds) `n`, and marks:
† a stub component was used (named in the footnote), ‡ the run's working tree was dirty; captions
name the demo set(s) behind the cells and ◊ marks a set other than the table's majority.

Rows of ours are (method, variant). The variant "" is the profile's own configuration: the row
`ground_truth` holds only runs without overrides (and runs logged before overrides were tagged).
Runs with overrides (`--set`, `--train`) form their own marked rows right under the method's,
e.g. `ground_truth` [train.iters=400], without paper or difference rows, so a number is never
reported under a budget it was not run with; every table's caption lists each variant's
overrides and config_id. A cell pools the runs (seeds) of one row: within one profile, as in
every report section, a variant label and a config_id are one-to-one (bench/variants.py).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from bench.metrics import RANDOM_DRAWS
from reports import stats
from reports.reference import PAPER_LABEL, Reference

DASH = "—"
STUB_MARK, DIRTY_MARK, DATA_MARK = "†", "‡", "◊"
CONTROL_TAG = "(control)"
PAPER_ROW, DIFF_ROW = f"↳ {PAPER_LABEL}", "↳ ours − paper"
# Policies (bench/policies/): Table 1 and the labeller tables are CoTPC's; the paper's
# Decision Transformer row sits in Tables 7 and 8 beside our `dt` instead.
COTPC, NO_LABELS = "cotpc", "none"
PAPER_DT, DT_POLICIES = "decision_transformer", ("dt", "dt_keys")
# Table 7's key-state-free baselines: the paper's row names -> ours (paper-only rows keep theirs)
PAPER_BASELINES = {
    "vanilla_bc": "bc",
    "behavior_transformer": "behavior_transformer",
    "decision_diffuser": "decision_diffuser",
    "maskdp": "maskdp",
}
N_BOOT = 2000


# -- what the registries say about rows and columns -------------------------------------------


@functools.cache
def controls() -> frozenset[str]:
    """Registered controls (bench.labelling `register(control=True)`): their rows come last in
    every table, tagged CONTROL_TAG, so each table reads "method vs controls"."""
    from bench.labelling import controls as registered  # noqa: PLC0415

    return frozenset(registered())


@functools.cache
def ablations() -> tuple[str, ...]:
    """Registered ablation presets (`register(ablation_of=...)`): the ablation tables' rows,
    left out of the main tables (Tables 1-2)."""
    from bench.labelling import ablations as registered  # noqa: PLC0415

    return tuple(a for abl in registered().values() for a in abl)


@functools.cache
def ablation_rows() -> tuple[str, ...]:
    """Rows of the ablation tables (paper Tables 3-4): each ablated method, then its ablations."""
    from bench.labelling import ablations as registered  # noqa: PLC0415

    return tuple(n for base, abl in registered().items() for n in (base, *abl))


@functools.cache
def split_order() -> tuple[str, ...]:
    """Column order of splits: seen, unseen, then the other splits tasks declare (Task.splits)."""
    from bench.tasks import all_tasks  # noqa: PLC0415

    return tuple(dict.fromkeys(["seen", "unseen", *(s for t in all_tasks() for s in t.splits)]))


@dataclass
class Table:
    """A rendered table: display strings, a caption and provenance footnotes."""

    title: str
    caption: str
    frame: pd.DataFrame
    footnotes: list[str] = field(default_factory=list)
    run_ids: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        body = (
            self.frame.to_markdown(index=False, disable_numparse=True)
            if len(self.frame)
            else "_No rows._"
        )
        notes = "\n".join(f"<sub>{n}</sub>  " for n in self.footnotes)
        return f"**{self.title}.** {self.caption}\n\n{body}\n\n{notes}\n"


# -- ordering ---------------------------------------------------------------------------------


def task_order(runs: pd.DataFrame, ref: Reference) -> list[str]:
    """The paper's task order, then any other task with runs (alphabetical)."""
    paper = ref.task_order()
    return paper + sorted(set(runs["task"]) - set(paper) - {""})


def method_order(methods: Iterable[str], ref: Reference) -> list[str]:
    """The paper's row order (as in its CSVs), then our other methods alphabetically, then the
    controls alphabetically."""
    paper = list(dict.fromkeys(list(ref.success["method"]) + list(ref.his["method"])))
    present = set(methods)
    order = [m for m in paper if m in present] + sorted(present - set(paper))
    return [m for m in order if m not in controls()] + sorted(present & controls())


def table_rows(
    present: Iterable[tuple[str, str]], paper_methods: Iterable[str], ref: Reference
) -> list[tuple[str, str]]:
    """(method, variant) rows in display order: methods as `method_order`, each method's
    profile row first (where it has runs or paper values), then its variants alphabetically."""
    present = set(present)
    paper = set(paper_methods)
    rows = []
    for m in method_order({m for m, _ in present} | paper, ref):
        if (m, "") in present or m in paper:
            rows.append((m, ""))
        rows += [(m, v) for v in sorted(v for pm, v in present if pm == m and v)]
    return rows


def row_label(method: str, variant: str = "") -> str:
    """'`ground_truth`' for the profile's row, '`ground_truth` [train.iters=400]' for a variant,
    '`uniform` (control)' for a control."""
    tag = f" {CONTROL_TAG}" if method in controls() else ""
    return f"`{method}`{tag}" + (f" [{variant}]" if variant else "")


def _row_groups(runs: pd.DataFrame, ref: Reference) -> Iterator[tuple[str, pd.DataFrame]]:
    """(row label, its runs) per (method, variant) row of `runs`, in display order."""
    present = zip(runs["method"], runs["variant"], strict=True)
    for m, v in table_rows(present, (), ref):
        yield row_label(m, v), runs[(runs["method"] == m) & (runs["variant"] == v)]


def split_columns(runs: pd.DataFrame) -> list[str]:
    """Splits that have a success metric, canonical order first (never `val`: tuning data)."""
    found = {c.split("/", 1)[1] for c in runs.columns if re.fullmatch(r"success_once/[^/]+", c)}
    found = {s for s in found if not s.endswith(("_ci_low", "_ci_high")) and s != "val"}
    return [s for s in split_order() if s in found] + sorted(found - set(split_order()))


def _task_splits(task: str, runs: pd.DataFrame, ref_success: pd.DataFrame) -> list[str]:
    have = set(ref_success.loc[ref_success["task"] == task, "split"])
    sub = runs[runs["task"] == task]
    for s in split_columns(sub):
        if sub[f"success_once/{s}"].notna().any():
            have.add(s)
    entry = _registered_task(task)
    have |= set(entry.splits) if entry is not None else set()
    if not have:
        have = {"seen", "unseen"}
    return [s for s in split_order() if s in have] + sorted(have - set(split_order()))


def _registered_task(name: str):
    """The task registry's entry for `name`, None for a task no longer registered."""
    from bench.errors import BenchError  # noqa: PLC0415
    from bench.tasks import get_task  # noqa: PLC0415

    try:
        return get_task(name)
    except BenchError:
        return None


def task_labels(runs: pd.DataFrame) -> dict[str, str]:
    """task -> display label (task_label tag of its newest run, else the task name)."""
    out: dict[str, str] = {}
    for t, lbl in zip(runs["task"], runs["task_label"], strict=True):
        out[t] = lbl or t
    return out


# -- formatting -------------------------------------------------------------------------------


def fmt_num(x: float, digits: int = 1) -> str:
    if x is None or not np.isfinite(x):
        return DASH
    if digits > 1 and 0 < abs(x) < 0.1:
        return f"{x:.3f}"
    return f"{x:.{digits}f}"


def fmt_diff(x: float, digits: int = 1) -> str:
    if x is None or not np.isfinite(x):
        return DASH
    return f"{x:+.{digits}f}".replace("-", "−")


def fmt_interval(
    mean: float, lo: float, hi: float, n: int, digits: int = 1, marks: str = ""
) -> str:
    """'72.0 [65.1, 78.4] n=3' (interval omitted when undefined)."""
    if not np.isfinite(mean):
        return DASH
    ci = (
        f" [{fmt_num(lo, digits)}, {fmt_num(hi, digits)}]"
        if np.isfinite(lo) and np.isfinite(hi)
        else ""
    )
    return f"{fmt_num(mean, digits)}{ci} n={n}{marks}"


def _marks(group: pd.DataFrame) -> str:
    m = ""
    if (group["stub"] != "").any():
        m += STUB_MARK
    if group["dirty"].any():
        m += DIRTY_MARK
    return m


# -- captions and provenance ------------------------------------------------------------------


def _join(xs) -> str:
    xs = [str(x) for x in xs]
    return ", ".join(xs) if xs else DASH


def seed_key(s: str) -> tuple[int, int | str]:
    """Sort key for seed tags: integers numerically, then anything else as text."""
    return (0, int(s)) if str(s).lstrip("-").isdigit() else (1, str(s))


def caption(used: pd.DataFrame, what: str, splits: Sequence[str] = ()) -> str:
    """Profile(s), seeds, episodes per run and split, commit(s) of the runs behind a table."""
    if used.empty:
        return f"{what} No runs of ours yet: every cell of ours is {DASH}."
    profiles = _join(f"`{p}`" for p in sorted(set(used["profile"])) if p)
    seeds = _join(sorted(set(used["seed"]) - {""}, key=seed_key))
    commits = []
    for c, g in used.groupby("git_commit"):
        commits.append(f"`{str(c)[:8] or '?'}`" + (" (dirty)" if g["dirty"].any() else ""))
    parts = [f"Profile {profiles}; seeds {seeds}; {len(used)} runs"]
    eps = []
    for s in splits:
        col = f"episodes/{s}"
        if col in used:
            vals = sorted({int(v) for v in used[col].dropna()})
            if vals:
                eps.append(f"{s} {' or '.join(map(str, vals))}")
    if eps:
        parts.append("episodes per run: " + "; ".join(eps) + " (a cell of n runs pools n × that)")
    parts.append(f"commit(s) {', '.join(commits)}")
    parts.append(demo_sets_caption(used))
    return f"{what} {'; '.join(parts)}.{variants_caption(used)}{controls_caption(used)}"


def controls_caption(used: pd.DataFrame) -> str:
    """' Rows tagged (control) ...' naming the controls among the table's runs, "" if none."""
    present = sorted(set(used["method"]) & controls())
    if not present:
        return ""
    return (
        f" Rows tagged {CONTROL_TAG} are controls, listed last ({', '.join(f'`{m}`' for m in present)}): "
        "key states chosen without looking at the demonstration; read every method against them."
    )


def variants_caption(used: pd.DataFrame) -> str:
    """' Variant rows (...): `m` [k=v] config_id `…`; …' for every marked row, "" if none."""
    var = used[used["variant"] != ""]
    if var.empty:
        return ""
    items = [
        f"{row_label(m, v)} config_id `{cid}`"
        for (m, v, cid), _ in var.groupby(["method", "variant", "config_id"], sort=True)
    ]
    return (
        " Variant rows (the profile with the overrides in brackets; each pools only runs of "
        "its config_id, never enters the profile's row): " + "; ".join(items) + "."
    )


GT_CONVENTION_TEXT = {
    "cotpc": "CoTPC's convention (the observation after the first step each predicate holds; "
    "StackCube's 'released' that step itself)",
    "infocon": "the public InfoCon his.py's convention (one observation earlier than CoTPC's, "
    "except StackCube's 'released')",
}


def his_notes(used: pd.DataFrame) -> str:
    """Caption sentences for HIS: the ground-truth convention of the runs, and how many runs left
    out trajectories whose ground-truth predicate never fired (bench/metrics.py)."""
    if used.empty:
        return ""
    conv = used["gt_convention"] if "gt_convention" in used else pd.Series(["cotpc"] * len(used))
    counts = conv.replace("", "cotpc").value_counts()
    if len(counts) == 1:
        c = counts.index[0]
        out = f"Ground-truth key states: {GT_CONVENTION_TEXT.get(c, f'convention {c!r}')}."
    else:
        mixed = ", ".join(f"{c}: {n} runs" for c, n in counts.items())
        out = f"Ground-truth key states: MIXED conventions ({mixed}); cells pool them."
    if "his/missing_gt_frac" in used:
        frac = used["his/missing_gt_frac"].fillna(0.0)
        if (frac > 0).any():
            out += (
                f" {int((frac > 0).sum())} run(s) left out trajectories whose ground-truth "
                f"predicate never fired (up to {100 * frac.max():.1f} % of a run's; "
                "bench/metrics.py)."
            )
    return out


def provenance(used: pd.DataFrame) -> list[str]:
    """Footnotes: the MLflow run ids per method and task; stub and dirty-tree runs named."""
    if used.empty:
        return []
    notes = []
    for (m, v), g in used.groupby(["method", "variant"], sort=True):
        per_task = "; ".join(
            f"{t}: {' '.join(gt['run_id'])}" for t, gt in g.groupby("task", sort=True)
        )
        notes.append(f"Runs {row_label(m, v)} — {per_task}")
    stub = used[used["stub"] != ""]
    for comp, g in stub.groupby("stub"):
        notes.append(f"{STUB_MARK} stub component(s) {comp}: runs {' '.join(g['run_id'])}")
    dirty = used[used["dirty"]]
    if len(dirty):
        notes.append(
            f"{DIRTY_MARK} uncommitted changes in the working tree: runs {' '.join(dirty['run_id'])}"
        )
    return notes + demo_sets_footnotes(used)


def _demo_sets(used: pd.DataFrame) -> dict[str, list[tuple[str, pd.DataFrame]]]:
    """task -> [(data hash, its runs)], the table's majority set first (most runs, then hash)."""
    hashes = used["data_hash"].replace("", "unrecorded") if "data_hash" in used else None
    df = used.assign(data_hash=hashes if hashes is not None else "unrecorded")
    out = {}
    for task, g in df.groupby("task", sort=True):
        groups = list(g.groupby("data_hash", sort=True))
        out[str(task)] = sorted(groups, key=lambda hg: -len(hg[1]))  # stable: ties by hash
    return out


def _set_name(h: str, g: pd.DataFrame, pins: dict[str, str]) -> str:
    """'PickCube-n100 `ab12…` (pinned: PickCube-n100-dart0.1)': the set and, where a manifest in
    reports/reference/demos/ pins it (`pins`: bench.manifest.pinned_data_hashes), which one."""
    names = sorted(set(g["demo_set"]) - {""}) if "demo_set" in g else []
    pin = pins.get(h)
    return f"{'/'.join(names) + ' ' if names else ''}`{h}`" + (f" (pinned: {pin})" if pin else "")


def demo_sets_caption(used: pd.DataFrame) -> str:
    """'demo sets (data_hash): PickCube PickCube-n100 `ab12…` (6 runs); …' for a caption.

    A table never pools different data silently: every set behind its cells is named, per task,
    with its run count; sets other than the task's majority carry DATA_MARK (see the footnote).
    """
    from bench.manifest import pinned_data_hashes

    pins = pinned_data_hashes()  # the manifests, read once per caption
    per_task = []
    for task, groups in _demo_sets(used).items():
        sets = [
            f"{_set_name(h, g, pins)} ({len(g)} run{'s' if len(g) > 1 else ''}{DATA_MARK if i else ''})"
            for i, (h, g) in enumerate(groups)
        ]
        per_task.append(f"{task} {' + '.join(sets)}")
    return "demo sets (data_hash): " + "; ".join(per_task)


def demo_sets_footnotes(used: pd.DataFrame) -> list[str]:
    """A DATA_MARK footnote naming the cells (method · task, seeds) whose runs used a demo set
    other than the table's majority for that task; none when every task has one set."""
    cells = []
    for task, groups in _demo_sets(used).items():
        major = groups[0][0]
        for h, g in groups[1:]:
            for method, gm in g.groupby("method", sort=True):
                seeds = ", ".join(sorted(map(str, gm["seed"]), key=seed_key))
                cells.append(f"`{method}` · {task} (seed {seeds}: `{h}`, majority `{major}`)")
    if not cells:
        return []
    return [f"{DATA_MARK} demo set differs from the table's majority: " + "; ".join(cells)]


# -- cells ------------------------------------------------------------------------------------


def success_cells(
    runs: pd.DataFrame, n_boot: int = N_BOOT, seed: int = 0, metric: str = "success_once"
) -> pd.DataFrame:
    """One row per (method, variant, task, split): mean success over runs, 95 % interval, in %.

    Columns: method, variant, task, split, mean, lo, hi, n, marks, run_ids. Runs without the
    split's success/episode metrics do not enter that cell. `metric`: another per-episode rate
    logged as `<metric>/<split>` (a sub-goal's `reached/<predicate>`), the same statistics.
    """
    rows = []
    for split in split_columns(runs):
        p_col, n_col = f"{metric}/{split}", f"episodes/{split}"
        if p_col not in runs or n_col not in runs:
            continue
        ok = runs[runs[p_col].notna() & (runs[n_col].fillna(0) > 0)]
        for (method, variant, task), g in ok.groupby(["method", "variant", "task"], sort=False):
            n_eps = g[n_col].to_numpy(float)
            k = np.round(g[p_col].to_numpy(float) * n_eps)
            mean, lo, hi = stats.bootstrap_runs_episodes(k, n_eps, n_boot=n_boot, seed=seed)
            rows.append(
                {
                    "method": method,
                    "variant": variant,
                    "task": task,
                    "split": split,
                    "mean": 100 * mean,
                    "lo": 100 * lo,
                    "hi": 100 * hi,
                    "n": len(g),
                    "marks": _marks(g),
                    "run_ids": list(g["run_id"]),
                }
            )
    cols = ["method", "variant", "task", "split", "mean", "lo", "hi", "n", "marks", "run_ids"]
    return pd.DataFrame(rows, columns=cols)


def mean_cells(
    runs: pd.DataFrame,
    metric: str,
    by: tuple[str, ...] = ("method", "variant", "task"),
    n_boot: int = N_BOOT,
    seed: int = 0,
    items: Mapping[str, np.ndarray] | None = None,
) -> pd.DataFrame:
    """One row per group: mean of `metric` over runs, its 95 % interval, min, max, n.

    The interval is a bootstrap over runs, then over items within each run when `items[run_id]`
    (e.g. per-trajectory HIS) is given for every run of the group; over runs only otherwise
    (none for a single run). The mean is always the mean of the logged metric.
    """
    rows = []
    items = items or {}
    if metric in runs:
        ok = runs[runs[metric].notna()]
        for key, g in ok.groupby(list(by), sort=False):
            x = g[metric].to_numpy(float)
            mean, lo, hi = stats.bootstrap_mean(x, n_boot=n_boot, seed=seed)
            if all(r in items for r in g["run_id"]):
                _, lo, hi = stats.bootstrap_nested(
                    [items[r] for r in g["run_id"]], n_boot=n_boot, seed=seed
                )
            rows.append(
                dict(zip(by, key, strict=True))
                | {
                    "mean": mean,
                    "lo": lo,
                    "hi": hi,
                    "min": float(x.min()),
                    "max": float(x.max()),
                    "n": len(g),
                    "marks": _marks(g),
                    "run_ids": list(g["run_id"]),
                }
            )
    return pd.DataFrame(
        rows, columns=[*by, "mean", "lo", "hi", "min", "max", "n", "marks", "run_ids"]
    )


# -- the interleaved ours / paper / difference layout -----------------------------------------


def interleaved(
    columns: list[tuple[tuple, str]],
    rows_shown: list[tuple[str, str]],
    ours: dict[tuple, tuple[str, float]],
    paper: dict[tuple, tuple[str, float]],
    digits: int = 1,
) -> pd.DataFrame:
    """Rows per (method, variant): ours, then for the profile's row (variant "") and if the paper
    has any of its cells, paper and ours − paper. Variants are never compared with the paper.

    `columns`: (key, header) pairs; `ours[(method, variant, *key)]` and `paper[(method, *key)]`
    = (text, value).
    """
    rows = []
    none = (DASH, np.nan)
    for m, v in rows_shown:
        mine = {h: ours.get((m, v, *k), none) for k, h in columns}
        rows.append({"method": row_label(m, v)} | {h: text for h, (text, _) in mine.items()})
        theirs = {h: paper[(m, *k)] for k, h in columns if (m, *k) in paper}
        if v or not theirs:
            continue
        rows.append({"method": PAPER_ROW} | {h: theirs.get(h, none)[0] for _, h in columns})
        diff = {
            h: fmt_diff(mine[h][1] - theirs[h][1], digits)
            if h in theirs and (m, v, *k) in ours
            else DASH
            for k, h in columns
        }
        rows.append({"method": DIFF_ROW} | diff)
    return pd.DataFrame(rows, columns=["method"] + [h for _, h in columns])


# -- the tables -------------------------------------------------------------------------------


def _restrict(
    runs: pd.DataFrame, methods: Sequence[str] | None, exclude: Sequence[str] = ()
) -> pd.DataFrame:
    df = runs if methods is None else runs[runs["method"].isin(methods)]
    return df[~df["method"].isin(exclude)]


def success_table(
    runs: pd.DataFrame,
    ref: Reference,
    title: str,
    ref_tables: tuple[str, ...] = ("main",),
    methods: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
    n_boot: int = N_BOOT,
    splits: Sequence[str] | None = None,
    note: str = "",
) -> tuple[Table, pd.DataFrame]:
    """Paper Table 1 layout (methods × tasks × splits), success rate in %. Returns (table, cells).

    `splits` restricts the columns (e.g. Table 7's seen only); `note` ends the caption's text.
    """
    used = _restrict(runs, methods, exclude)
    cells = success_cells(used, n_boot=n_boot)
    used = used[used["run_id"].isin({r for ids in cells["run_ids"] for r in ids})]
    ref_s = ref.success_for(ref_tables, tuple(methods) if methods is not None else None)
    ref_s = ref_s[~ref_s["method"].isin(exclude)]
    labels = task_labels(runs)
    columns = []
    for t in task_order(used, ref):
        if t not in set(ref_s["task"]) | set(cells["task"]):
            continue
        for s in _task_splits(t, used, ref_s):
            if splits is None or s in splits:
                columns.append(((t, s), f"{labels.get(t, t)} · {s}"))
    ours = {
        (r.method, r.variant, r.task, r.split): (
            fmt_interval(r.mean, r.lo, r.hi, r.n, 1, r.marks),
            r.mean,
        )
        for r in cells.itertuples()
    }
    paper = {
        (r.method, r.task, r.split): (fmt_num(r.value, 1), float(r.value))
        for r in ref_s.itertuples()
    }
    rows = table_rows(zip(cells["method"], cells["variant"], strict=True), ref_s["method"], ref)
    frame = interleaved(columns, rows, ours, paper, digits=1)
    what = (
        "Success rate (%, success at any step): mean over runs (seeds), 95 % interval "
        "(bootstrap over seeds then episodes; Wilson for one run), n = runs. " + note
    ).strip()
    shown = sorted({s for (_, s), _ in columns}, key=lambda s: (*split_order(), s).index(s))
    return Table(
        title, caption(used, what, shown), frame, provenance(used), list(used["run_id"])
    ), cells


def reached_table(
    runs: pd.DataFrame,
    ref: Reference,
    title: str,
    methods: Sequence[str] | None = None,
    n_boot: int = N_BOOT,
) -> Table | None:
    """Sub-goals reached (%): per task, key state (the task's predicates, in its key-state order)
    and split, the share of episodes in which the key state held at some step (bench.evaluate
    `reached`), as Table 1's cells; None when no run records them (runs before 2026-12-24).
    A diagnosis of where policies fail, beside success (no paper values, no tests)."""
    used = _restrict(runs, methods)
    found = [re.fullmatch(r"reached/(.+)/([^/]+)", c) for c in used.columns]
    flags = list(dict.fromkeys(m.group(1) for m in found if m))
    cells = (
        pd.concat(
            [success_cells(used, n_boot, metric=f"reached/{f}").assign(flag=f) for f in flags],
            ignore_index=True,
        )
        if flags
        else pd.DataFrame()
    )
    if cells.empty:
        return None
    used = used[used["run_id"].isin({r for ids in cells["run_ids"] for r in ids})]
    labels = task_labels(runs)
    columns = []
    for t in task_order(used, ref):
        task = _registered_task(t)
        order = [k.flag for k in task.key_states] if task else []
        here = set(cells[cells["task"] == t]["flag"])
        for f in [*[f for f in order if f in here], *sorted(here - set(order))]:
            have = set(cells[(cells["task"] == t) & (cells["flag"] == f)]["split"])
            for sp in sorted(have, key=lambda x: ((*split_order(), x).index(x), x)):
                columns.append(((t, f, sp), f"{labels.get(t, t)} · {f} · {sp}"))
    ours = {
        (r.method, r.variant, r.task, r.flag, r.split): (
            fmt_interval(r.mean, r.lo, r.hi, r.n, 1, r.marks),
            r.mean,
        )
        for r in cells.itertuples()
    }
    rows = table_rows(zip(cells["method"], cells["variant"], strict=True), [], ref)
    frame = interleaved(columns, rows, ours, {}, digits=1)
    what = (
        "Sub-goals reached (%): episodes in which each key state held at some step (the "
        "task's predicates; success is the last sub-goal), mean over runs (seeds), 95 % "
        "interval (bootstrap over seeds then episodes; Wilson for one run), n = runs; only runs "
        "that record them. Where a policy fails, not a ranking: comparisons are tested on "
        "success."
    )
    shown = sorted({c[0][2] for c in columns}, key=lambda s: (*split_order(), s).index(s))
    return Table(title, caption(used, what, shown), frame, provenance(used), list(used["run_id"]))


def his_table(
    runs: pd.DataFrame,
    ref: Reference,
    title: str,
    ref_table: str = "main",
    methods: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
    n_boot: int = N_BOOT,
    per_traj: Mapping[str, np.ndarray] | None = None,
) -> tuple[Table, pd.DataFrame]:
    """Paper Table 2 layout (methods × tasks): HIS, lower is closer to the human key states.

    `per_traj[run_id]`: the run's per-trajectory HIS (from labels.json), for the interval.
    """
    used = _restrict(runs, methods, exclude)
    cells = mean_cells(used, "his", n_boot=n_boot, items=per_traj)
    used = used[used["run_id"].isin({r for ids in cells["run_ids"] for r in ids})]
    ref_h = ref.his_for(ref_table)
    if methods is not None:
        ref_h = ref_h[ref_h["method"].isin(methods)]
    ref_h = ref_h[~ref_h["method"].isin(exclude)]
    labels = task_labels(runs)
    columns = [
        ((t,), labels.get(t, t))
        for t in task_order(used, ref)
        if t in set(ref_h["task"]) | set(cells["task"])
    ]
    ours = {
        (r.method, r.variant, r.task): (fmt_interval(r.mean, r.lo, r.hi, r.n, 2, r.marks), r.mean)
        for r in cells.itertuples()
    }
    paper = {(r.method, r.task): (fmt_num(r.value, 2), float(r.value)) for r in ref_h.itertuples()}
    rows = table_rows(zip(cells["method"], cells["variant"], strict=True), ref_h["method"], ref)
    frame = interleaved(columns, rows, ours, paper, digits=2)
    what = (
        "HIS (steps from each ground-truth key state to the first predicted key state at or "
        "after it, summed over key states, mean over trajectories; lower is better): mean over "
        "runs, 95 % interval by bootstrap over runs then trajectories (per-trajectory HIS from "
        "labels.json; over runs only where a run has none), n = runs. " + his_notes(used)
    ).strip()
    return Table(title, caption(used, what), frame, provenance(used), list(used["run_id"])), cells


def _key_names(task: str, n: int) -> list[str]:
    entry = _registered_task(task)
    names = [ks.description for ks in entry.key_states] + ["end"] if entry else []
    return [names[i] if i < len(names) and len(names) == n else f"key {i}" for i in range(n)]


def his_keys_table(runs: pd.DataFrame, ref: Reference, title: str) -> Table:
    """Appendix: per ground-truth key state, the delay mean / median / max (mean over runs)."""
    rows = []
    used_ids: set[str] = set()
    labels = task_labels(runs)
    for t in task_order(runs, ref):
        sub = runs[runs["task"] == t]
        idx = sorted(
            {
                int(m.group(1))
                for c in sub.columns
                if (m := re.fullmatch(r"his/key(\d+)/mean", c)) and sub[c].notna().any()
            }
        )
        if not idx:
            continue
        names = _key_names(t, max(idx) + 1)
        for name, g in _row_groups(sub, ref):
            row = {"method": name, "task": labels.get(t, t)}
            have = False
            for i in idx:
                vals = [
                    g[f"his/key{i}/{s}"].mean() if f"his/key{i}/{s}" in g else np.nan
                    for s in ("mean", "median", "max")
                ]
                have |= bool(np.isfinite(vals[0]))
                row[f"{i}: {names[i]}"] = " / ".join(fmt_num(v, 1) for v in vals)
            if have:
                undef = g["his/undefined_frac"].mean() if "his/undefined_frac" in g else np.nan
                row["no key at/after (%)"] = fmt_num(100 * undef, 1)
                used_ids |= set(g.loc[g[f"his/key{idx[0]}/mean"].notna(), "run_id"])
                row["n"] = str(int(g[f"his/key{idx[0]}/mean"].notna().sum())) + _marks(g)
                rows.append(row)
    frame = pd.DataFrame(rows).fillna(DASH) if rows else pd.DataFrame(columns=["method", "task"])
    used = runs[runs["run_id"].isin(used_ids)]
    what = (
        "Per-key HIS delay (steps), mean / median / max over trajectories, each averaged over "
        "runs; key states numbered in time order as in bench/tasks.py. 'no key at/after': share "
        "of ground-truth keys with no predicted key at or after them (the trajectory end then "
        "counts as the predicted key, bench/metrics.py). " + his_notes(used)
    ).strip()
    return Table(title, caption(used, what), frame, provenance(used), list(used["run_id"]))


# -- key-state precision beside HIS (issue 26): Tables 2b and 2c ------------------------------

# (metric, header, digits) of Table 2b; bench.metrics.key_state_metrics names the metrics
KEYS_COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("keys/count", "K", 1),
    ("keys/precision_5", "P@5", 2),
    ("keys/recall_5", "R@5", 2),
    ("keys/f1_2", "F1@2", 2),
    ("keys/f1_5", "F1@5", 2),
    ("keys/f1_10", "F1@10", 2),
    ("keys/mirror", "mirror", 1),
    ("keys/two_sided", "two-sided", 1),
)
# Table 2c: each labeller's HIS beside the controls given its own K per trajectory, its F1@5
MATCHED_COLUMNS: tuple[tuple[str, str, int], ...] = (
    ("keys/count", "K", 1),
    ("his", "HIS", 2),
    ("keys/uniform_k/his", "HIS uniform@K", 2),
    ("keys/random_k/his", "HIS random@K", 2),
    ("keys/f1_5", "F1@5", 2),
)
# (header, labeller's metric, control's metric, +1 if higher is better): paired comparisons
MATCHED_WINS: tuple[tuple[str, str, str, int], ...] = (
    ("HIS − uniform@K", "his", "keys/uniform_k/his", -1),
    ("HIS − random@K", "his", "keys/random_k/his", -1),
    ("F1@5 − uniform@K", "keys/f1_5", "keys/uniform_k/f1_5", 1),
    ("F1@5 − random@K", "keys/f1_5", "keys/random_k/f1_5", 1),
)
KEYS_DEFINITION = (
    "Definitions (bench/metrics.py). The end state counts on neither side: it is the last "
    "ground-truth key state of every task and known without looking at the data. K: predicted "
    "key states per trajectory besides the end. P@τ / R@τ / F1@τ: precision, recall and F1 of "
    "the largest one-to-one matching of predicted to ground-truth key states within τ steps "
    "(as boundary F1 in temporal action segmentation; precision is undefined, and left out, "
    "where K = 0); precision and recall at τ = 2 and 10 are logged too (keys/precision_2, …). "
    "mirror: mean over predicted key states of the steps to the nearest ground-truth key state "
    "(HIS never charges a key state that matches nothing; this does). two-sided: the mean of "
    "HIS's per-key delay and the mirror. Each is a mean over trajectories per run, then over runs."
)
MATCHED_DEFINITION = (
    "Definitions (bench/metrics.py matched_k_scores). Per trajectory, each control gets as many "
    "key states besides the end as the labeller produced there, plus the end (which the "
    "controls always place): `uniform` evenly spaced, `random` the mean of "
    f"{RANDOM_DRAWS} draws seeded by the run seed. A labeller not better than these is not better than K states chosen without "
    "looking at the data. Difference columns: labeller − control on the same trajectories, mean "
    "and 95 % interval (bootstrap over runs then trajectories); ✓ where the interval lies on "
    "the better side of 0 (lower HIS, higher F1), ✗ where on the worse side, ~ where it holds 0."
)


def fmt_mean_ci(mean: float, lo: float, hi: float, digits: int = 2) -> str:
    """'0.62 [0.55, 0.70]' (interval omitted when undefined)."""
    if not np.isfinite(mean):
        return DASH
    ok = np.isfinite(lo) and np.isfinite(hi)
    return fmt_num(mean, digits) + (
        f" [{fmt_num(lo, digits)}, {fmt_num(hi, digits)}]" if ok else ""
    )


def with_recomputed(
    runs: pd.DataFrame, metrics: Iterable[str], per_traj: Mapping[str, Mapping[str, np.ndarray]]
) -> tuple[pd.DataFrame, int]:
    """`runs` with each metric that a run did not log filled from its labels.json
    (`per_traj[run_id][metric]`: the mean of its finite values); and how many runs were filled."""
    out = runs.copy()
    filled: set[str] = set()
    for m in metrics:
        col = out[m].astype(float) if m in out else pd.Series(np.nan, index=out.index)
        for i, rid in zip(out.index, out["run_id"], strict=True):
            x = np.asarray(per_traj.get(rid, {}).get(m, []), dtype=float)
            if not np.isfinite(col.loc[i]) and np.isfinite(x).any():
                col.loc[i] = float(x[np.isfinite(x)].mean())
                filled.add(rid)
        out[m] = col
    return out, len(filled)


def paired_difference(
    run_ids: Iterable[str],
    own: str,
    control: str,
    sign: int,
    per_traj: Mapping[str, Mapping[str, np.ndarray]],
    n_boot: int = N_BOOT,
) -> str:
    """'✓ −2.31 [−3.10, −1.52]': labeller − control per trajectory (the same trajectories),
    bootstrap over runs then trajectories (stats.bootstrap_nested); ✓ / ✗ / ~ as the interval
    lies on the better side of 0 (`sign` +1: higher is better), the worse side, or holds 0.
    DASH unless every run has per-trajectory values."""
    ids = list(run_ids)
    if not ids or not all(own in per_traj.get(r, {}) for r in ids):
        return DASH
    diffs = [np.asarray(per_traj[r][own]) - np.asarray(per_traj[r][control]) for r in ids]
    mean, lo, hi = stats.bootstrap_nested(diffs, n_boot=n_boot)
    if not np.isfinite(mean):
        return DASH
    better, worse = (lo > 0, hi < 0) if sign > 0 else (hi < 0, lo > 0)
    mark = "✓" if better else "✗" if worse else "~"
    return f"{mark} {fmt_diff(mean, 2)} [{fmt_diff(lo, 2)}, {fmt_diff(hi, 2)}]"


def _keys_frame(
    runs: pd.DataFrame,
    ref: Reference,
    columns: Sequence[tuple[str, str, int]],
    per_traj: Mapping[str, Mapping[str, np.ndarray]],
    n_boot: int,
    wins: Sequence[tuple[str, str, str, int]] = (),
) -> tuple[pd.DataFrame, set[str]]:
    """Rows (method, variant) × task; `columns` as mean [95 % interval] (mean_cells: bootstrap
    over runs then trajectories), then the paired `wins` columns. Returns the frame and the ids
    of the runs it shows."""
    cells = {}
    for m, _, _ in columns:
        items = {r: v[m] for r, v in per_traj.items() if m in v}
        for c in mean_cells(runs, m, n_boot=n_boot, items=items).itertuples():
            cells[(m, c.method, c.variant, c.task)] = c
    labels, rows, used = task_labels(runs), [], set()
    present = list(zip(runs["method"], runs["variant"], strict=True))
    for t in task_order(runs, ref):
        for m, v in table_rows(present, (), ref):
            g = runs[(runs["method"] == m) & (runs["variant"] == v) & (runs["task"] == t)]
            shown = [cells.get((metric, m, v, t)) for metric, _, _ in columns]
            if g.empty or not any(c is not None and c.n for c in shown[1:]):
                continue
            row = {"method": row_label(m, v), "task": labels.get(t, t)}
            for (_, header, digits), c in zip(columns, shown, strict=True):
                row[header] = fmt_mean_ci(c.mean, c.lo, c.hi, digits) if c is not None else DASH
                used |= set(c.run_ids) if c is not None else set()
            for header, own, control, sign in wins:
                row[header] = paired_difference(g["run_id"], own, control, sign, per_traj, n_boot)
            row["n"] = str(len(g)) + _marks(g)
            rows.append(row)
    heads = ["method", "task", *(h for _, h, _ in columns), *(h for h, *_ in wins), "n"]
    return pd.DataFrame(rows, columns=heads), used


def keys_tables(
    runs: pd.DataFrame,
    ref: Reference,
    number: str = "2",
    methods: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
    n_boot: int = N_BOOT,
    per_traj: Mapping[str, Mapping[str, np.ndarray]] | None = None,
) -> list[Table]:
    """Tables <number>b (key-state precision) and <number>c (HIS at matched K), beside Table
    <number>'s HIS, for every labeller and control: rows (method, variant) × task.

    `per_traj[run_id][metric]`: per-trajectory values recomputed from the run's labels.json
    (reports.build.per_traj_keys), for the intervals, the paired differences, and the values of
    runs logged before these metrics existed (counted in the caption). Only runs with these
    metrics (logged or recomputed) enter, so a row's HIS pools the same runs as its matched
    controls. The paper reports none of these: no paper rows.
    """
    per_traj = per_traj or {}
    metrics = sorted({m for m, _, _ in (*KEYS_COLUMNS, *MATCHED_COLUMNS)})
    used, n_filled = with_recomputed(_restrict(runs, methods, exclude), metrics, per_traj)
    used = used[used["keys/count"].notna()]  # every column of a row pools the same runs
    filled = (
        f" {n_filled} run(s) predate these metrics: their values are recomputed from their "
        "labels.json by the same functions (bench/metrics.py)."
        if n_filled
        else ""
    )
    out = []
    for suffix, title, columns, wins, definition in (
        ("b", "key-state precision", KEYS_COLUMNS, (), KEYS_DEFINITION),
        ("c", "HIS at matched K", MATCHED_COLUMNS, MATCHED_WINS, MATCHED_DEFINITION),
    ):
        frame, ids = _keys_frame(used, ref, columns, per_traj, n_boot, wins)
        shown = used[used["run_id"].isin(ids)]
        what = (
            "Mean over runs (seeds) [95 % interval: bootstrap over runs then trajectories, "
            "per-trajectory values from labels.json; over runs only where a run has none]; "
            "n = runs; definitions under the table." + filled + " " + his_notes(shown)
        ).strip()
        table = Table(
            f"Table {number}{suffix} — {title}",
            caption(shown, what),
            frame,
            [definition, *provenance(shown)],
            list(shown["run_id"]),
        )
        out.append(table)
    return out


def concepts_table(runs: pd.DataFrame, ref: Reference, title: str, n_boot: int = N_BOOT) -> Table:
    """Paper Table 5: activated concepts (codebook entries used), ours (mean, min–max) vs paper (± spread)."""
    cells = mean_cells(runs, "concepts/activated", n_boot=n_boot)
    used = runs[runs["run_id"].isin({r for ids in cells["run_ids"] for r in ids})]
    labels = task_labels(runs)
    columns = [
        ((t,), labels.get(t, t))
        for t in task_order(used, ref)
        if t in set(ref.concepts["task"]) | set(cells["task"])
    ]
    ours = {
        (r.method, r.variant, r.task): (
            f"{fmt_num(r.mean, 1)} ({fmt_num(r.min, 1)}–{fmt_num(r.max, 1)}) n={r.n}{r.marks}",
            r.mean,
        )
        for r in cells.itertuples()
    }
    paper = {
        (r.method, r.task): (f"{fmt_num(r.value, 1)} ± {fmt_num(r.spread, 1)}", float(r.value))
        for r in ref.concepts.itertuples()
    }
    rows = table_rows(
        zip(cells["method"], cells["variant"], strict=True), ref.concepts["method"], ref
    )
    frame = interleaved(columns, rows, ours, paper, digits=1)
    what = (
        "Activated concepts (codebook entries a labelled trajectory uses, mean over the "
        "demonstrations): mean over runs (min–max over runs), n = runs. The paper's `infocon` row is its 'with reconstruction "
        "pretraining' column, `infocon_no_pretrain` its 'without'."
    )
    return Table(title, caption(used, what), frame, provenance(used), list(used["run_id"]))


def concept_rates_table(runs: pd.DataFrame, ref: Reference, title: str) -> Table:
    """Paper Table 9: per-concept activation rate (%), mean over runs, one row per method × task."""
    idx = sorted(
        {int(m.group(1)) for c in runs.columns if (m := re.fullmatch(r"concepts/rate/(\d+)", c))}
    )
    rows, used_ids = [], set()
    labels = task_labels(runs)
    for t in task_order(runs, ref):
        sub = runs[runs["task"] == t]
        for name, g in _row_groups(sub, ref):
            have = (
                g[[f"concepts/rate/{i}" for i in idx]].notna().any(axis=1)
                if idx
                else pd.Series(False)
            )
            if not have.any():
                continue
            g = g[have.to_numpy()]
            used_ids |= set(g["run_id"])
            row = {"method": name, "task": labels.get(t, t), "n": f"{len(g)}{_marks(g)}"}
            for i in idx:
                row[f"c{i}"] = fmt_num(100 * g[f"concepts/rate/{i}"].mean(), 0)
            rows.append(row)
    frame = pd.DataFrame(rows) if rows else pd.DataFrame(columns=["method", "task", "n"])
    used = runs[runs["run_id"].isin(used_ids)]
    what = (
        "Per-concept activation rate (% of labelled trajectories in which concept k is used), "
        "mean over runs. The paper's Table 9 values are not in reports/reference/, so no "
        "comparison row."
    )
    return Table(title, caption(used, what), frame, provenance(used), list(used["run_id"]))


def _scored_runs(g: pd.DataFrame, split: str) -> pd.DataFrame:
    """The runs of `g` with a success rate on `split` from at least one episode."""
    col, ncol = f"success_once/{split}", f"episodes/{split}"
    ok = g[g[col].notna()]
    if ncol in ok:
        ok = ok[ok[ncol].fillna(1) > 0]
    return ok


def iqm_tables(runs: pd.DataFrame, ref: Reference, title: str, n_boot: int = N_BOOT) -> list[Table]:
    """The across-tasks IQM over all the table's tasks, and, where not every row ran them all
    but some tasks are common to every row, the same over those tasks (every row then has one)."""
    out = [iqm_table(runs, ref, title, n_boot=n_boot)]
    scored = _iqm_scored(runs, ref) if not runs.empty and split_columns(runs) else {}
    every, common = _iqm_task_sets(scored, common=False), _iqm_task_sets(scored, common=True)
    if every != common and any(common.values()):
        out.append(
            iqm_table(
                runs, ref, f"{title}, over the tasks every row ran", n_boot=n_boot, common=True
            )
        )
    return out


def _iqm_scored(
    runs: pd.DataFrame, ref: Reference
) -> dict[tuple[str, str], dict[str, pd.DataFrame]]:
    """Per (method, variant) row in display order, per split shown: its runs with a rate."""
    splits = split_columns(runs)
    n_tasks = {s: runs.loc[runs[f"success_once/{s}"].notna(), "task"].nunique() for s in splits}
    splits = [s for s in splits if n_tasks[s] == max(n_tasks.values())]
    order = table_rows(zip(runs["method"], runs["variant"], strict=True), (), ref)
    return {
        (m, v): {
            s: _scored_runs(runs[(runs["method"] == m) & (runs["variant"] == v)], s) for s in splits
        }
        for m, v in order
    }


def _iqm_task_sets(
    scored: dict[tuple[str, str], dict[str, pd.DataFrame]], common: bool
) -> dict[str, set[str]]:
    """Per split of `scored` (`_iqm_scored`), the tasks an IQM row is over: every task of the
    table, or (common) those every row with runs on the split ran."""
    join = set.intersection if common else set.union
    out = {}
    for s in next(iter(scored.values()), {}):
        covered = [set(b[s]["task"]) for b in scored.values() if len(b[s])]
        out[s] = join(*covered) if covered else set()
    return out


def iqm_table(
    runs: pd.DataFrame,
    ref: Reference,
    title: str,
    cells: pd.DataFrame | None = None,
    n_boot: int = N_BOOT,
    common: bool = False,
) -> Table:
    """Across tasks: interquartile mean of per-run success (%) with a stratified bootstrap interval.

    Splits shown are those present for the most tasks (seen, unseen). Every row is over the same
    tasks, all the table's tasks on the split, so the rows compare; a row that has not run them
    all has no IQM there (its tasks and the missing ones are listed). `common`: over the tasks
    every row ran on the split instead, the others left out. The paper's IQM is over
    its per-task values for those tasks (one value per task, no interval); one row per
    (method, variant), the paper's IQM beside the profile's row only.
    """
    if not split_columns(runs) or runs.empty:
        return Table(
            title,
            caption(runs.iloc[0:0], "Interquartile mean across tasks."),
            pd.DataFrame(columns=["method"]),
            [],
        )
    ref_s = ref.success_for(("main", "ablation"))
    scored = _iqm_scored(runs, ref)
    # one task set per split for every row, so that the rows compare; a row that misses one of
    # them has no IQM (rliable's score matrix is runs x tasks, full)
    tasks = _iqm_task_sets(scored, common)
    splits = list(tasks)
    rows, used_ids, incomplete = [], set(), set()
    for (m, variant), by_split in scored.items():
        row: dict[str, str] = {"method": row_label(m, variant)}
        # the paper's IQM sits beside the profile's row only, never beside a variant's
        ref_m = ref_s.iloc[0:0] if variant else ref_s[ref_s["method"] == m]
        any_data = False
        for s in splits:
            col = f"success_once/{s}"
            ok = by_split[s][by_split[s]["task"].isin(tasks[s])]
            per_task = {t: 100 * gt[col].to_numpy(float) for t, gt in ok.groupby("task", sort=True)}
            any_data |= bool(per_task)
            tasks_txt = ", ".join(f"{t} ({len(v)})" for t, v in per_task.items())
            missing = sorted(tasks[s] - set(per_task))
            if missing:
                incomplete.add(row["method"])
                row[f"IQM {s} (%)"] = DASH
                row[f"tasks (runs) {s}"] = f"{tasks_txt or DASH}; not run: {', '.join(missing)}"
                row[f"{PAPER_LABEL} {s}"] = row[f"ours − paper {s}"] = DASH
                continue
            point, lo, hi = stats.iqm_stratified_bootstrap(list(per_task.values()), n_boot=n_boot)
            used_ids |= set(ok["run_id"])
            pv = ref_m[(ref_m["split"] == s) & ref_m["task"].isin(per_task)]
            paper_iqm = (
                float(stats.iqm(pv["value"].to_numpy(float)))
                if len(pv) == len(per_task) and len(pv)
                else np.nan
            )
            row[f"IQM {s} (%)"] = f"{fmt_num(point)} [{fmt_num(lo)}, {fmt_num(hi)}]{_marks(ok)}"
            row[f"tasks (runs) {s}"] = tasks_txt
            row[f"{PAPER_LABEL} {s}"] = fmt_num(paper_iqm)
            row[f"ours − paper {s}"] = fmt_diff(point - paper_iqm)
        if any_data:
            rows.append(row)
    used = runs[runs["run_id"].isin(used_ids)]
    what = (
        "Across tasks: interquartile mean (IQM) of per-run success rates (%) over all (task, run) "
        "pairs, 95 % stratified bootstrap interval (runs resampled within each task; rliable's "
        "recipe). Every row is over the same tasks, so the rows compare: "
        + (
            "the tasks every row ran on the split ("
            + "; ".join(f"{s}: {', '.join(sorted(ts)) or DASH}" for s, ts in tasks.items())
            + "), the others left out"
            if common
            else "all the table's tasks on the split"
        )
        + "; the paper's IQM is over the same tasks."
    )
    if incomplete:
        what += (
            f" {DASH} for a row that has not run every task (listed beside it): "
            + ", ".join(sorted(incomplete))
            + "."
        )
    frame = pd.DataFrame(rows) if rows else pd.DataFrame(columns=["method"])
    return Table(title, caption(used, what, splits), frame, provenance(used), list(used["run_id"]))


# -- policies: paper Tables 7 and 8 ------------------------------------------------------------


def policy_row(policy: str, method: str) -> str:
    """A run's row in the policy tables: the policy alone without key states (`bc`), else
    `policy · method` (`dt_keys · infocon`, `cotpc · awe`)."""
    return policy if method == NO_LABELS else f"{policy} · {method}"


def _policy_view(
    runs: pd.DataFrame, keep: Callable[[str, str], bool], paper: pd.DataFrame, ref: Reference
) -> tuple[pd.DataFrame, Reference]:
    """The runs whose (policy, method) `keep` accepts, `method` renamed to their policy row,
    and a Reference holding only `paper` (success rows already named as ours, in row order)."""
    kept = [keep(p, m) for p, m in zip(runs["policy"], runs["method"], strict=True)]
    sel = runs.loc[pd.Series(kept, index=runs.index, dtype=bool)]
    rows = [policy_row(p, m) for p, m in zip(sel["policy"], sel["method"], strict=True)]
    return sel.assign(method=rows), Reference(paper, ref.his.iloc[0:0], ref.concepts.iloc[0:0])


def _renamed(ref: Reference, table: str, names: Mapping[str, str]) -> pd.DataFrame:
    """The paper's success rows of `table` for the methods in `names`, renamed to ours."""
    df = ref.success[(ref.success["table"] == table) & ref.success["method"].isin(names)]
    return df.assign(method=df["method"].map(names))


def baselines_table(runs: pd.DataFrame, ref: Reference, title: str, n_boot: int = N_BOOT) -> Table:
    """Paper Table 7: seen success of the key-state-free policies (bc, dt) beside CoTPC's rows."""
    cotpc_methods = {
        m: policy_row(COTPC, m)
        for m in ref.success_for(("main",))["method"]
        if m != PAPER_DT and m not in ablations()
    }
    paper = pd.concat(
        [
            _renamed(ref, "extra_baselines", PAPER_BASELINES),
            _renamed(ref, "main", {PAPER_DT: "dt"}),
            _renamed(ref, "main", cotpc_methods),
        ],
        ignore_index=True,
    )

    def keep(policy: str, method: str) -> bool:
        if policy == COTPC:
            return method not in ablations()
        return method == NO_LABELS

    view, pref = _policy_view(runs, keep, paper, ref)
    note = (
        "Rows: policies without key states (`--method none`) and CoTPC with each labeller "
        "(`cotpc · method`); the paper's vanilla BC, Behavior Transformer, Decision Diffuser "
        "and MaskDP rows are its Table 7, its DT and CoTPC rows its Table 1. Seen seeds only, "
        "as the paper's Table 7."
    )
    tables = tuple(dict.fromkeys(paper["table"]))
    return success_table(view, pref, title, tables, n_boot=n_boot, splits=("seen",), note=note)[0]


def dt_table(runs: pd.DataFrame, ref: Reference, title: str, n_boot: int = N_BOOT) -> Table:
    """Paper Table 8: the Decision Transformer without (`dt`) and with key states
    (`dt_keys · <labeller>`), every split."""
    view, pref = _policy_view(
        runs, lambda p, m: p in DT_POLICIES, _renamed(ref, "main", {PAPER_DT: "dt"}), ref
    )
    note = (
        "`dt`: a causal GPT over states and actions, no key states; `dt_keys · m`: the same "
        "network with a head predicting the upcoming key state of labeller m (the paper's "
        "'DT & GT', 'DT & InfoCon'). The paper's `dt` row is its Decision Transformer; its "
        "DT & GT and DT & InfoCon values are not in reports/reference/paper_success_rates.csv, "
        "so those rows have no comparison."
    )
    return success_table(view, pref, title, ("main",), n_boot=n_boot, note=note)[0]


# -- paired comparisons: every method against the control and ground truth ------------------------

# The references every method is compared with: the control that never looks at the data, and
# the human-defined key states.
COMPARE_WITH = ("uniform", "ground_truth")
COMPARE_MARK = "✱"
# A marked comparison that also survives Benjamini-Hochberg at this false-discovery rate over
# all of its table's comparisons (reports/stats.benjamini_hochberg): the ones to believe first
# when a table makes dozens of tests.
FDR_Q = 0.05
FDR_MARK = "✱✱"
COMPARE_LEVEL = 0.95  # the comparisons' interval level
# Measured with reports/stats.compare on simulated pairs of one method (3 seeds × 100 episodes,
# 300 replications, tests/test_stats_compare.py): the rate at which the interval excludes 0.
FALSE_POSITIVE_NOTE = (
    "two draws of one method are marked in 2–6 % of simulated replications of 3 seeds × 100 "
    "episodes with a seed-to-seed spread up to 4 points, 8–9 % with 7.5 points "
    "(tests/test_stats_compare.py)"
)

# Items of one run in one column: (item keys or None where unnamed, values).
Items = tuple[Sequence[str] | None, np.ndarray]


def comparison_cells(
    runs: pd.DataFrame,
    items: Mapping[tuple[str, str], Items],
    columns: Sequence[str],
    ref: Reference,
    references: Sequence[str] = COMPARE_WITH,
    higher_is_better: bool = True,
    scale: float = 1.0,
    n_boot: int = N_BOOT,
    seed: int = 0,
) -> pd.DataFrame:
    """One row per (method, reference, task, column): X − reference by reports/stats.compare.

    `runs`: run frame rows (run_id, method, variant, task, seed) of the profile's own rows;
    `items[(run_id, column)]`: that run's per-item values in that column (episodes of a split,
    trajectories for HIS). Only variant "" rows are compared; a method is compared with each
    reference present in the same task and column, once per unordered pair.
    """
    rows = []
    own = runs[runs["variant"] == ""] if "variant" in runs else runs
    labels = task_labels(own) if "task_label" in own else {}

    def method_runs(g: pd.DataFrame, col: str) -> stats.Runs | None:
        got = [(r.seed, items[(r.run_id, col)]) for r in g.itertuples() if (r.run_id, col) in items]
        if not got:
            return None
        keys = [k for _, (k, _) in got]
        named = [k for k in keys if k is not None] if all(k is not None for k in keys) else None
        return stats.Runs.from_runs([v for _, (_, v) in got], [s for s, _ in got], named)

    cells = [(t, c, g) for t, g in own.groupby("task", sort=False) for c in columns]
    for task, col, cell in cells:
        found = {m: method_runs(g, col) for m, g in cell.groupby("method", sort=False)}
        by_method = {m: r for m, r in found.items() if r is not None}
        done: set[frozenset[str]] = set()
        for ref_m in references:
            if ref_m not in by_method:
                continue
            for m in method_order(by_method, ref):
                if m == ref_m or frozenset((m, ref_m)) in done:
                    continue
                done.add(frozenset((m, ref_m)))
                c = stats.compare(
                    by_method[m],
                    by_method[ref_m],
                    higher_is_better,
                    n_boot=n_boot,
                    level=COMPARE_LEVEL,
                    seed=seed,
                )
                rows.append(
                    {
                        "method": m,
                        "reference": ref_m,
                        "task": task,
                        "task_label": labels.get(task, task),
                        "column": col,
                        "diff": scale * c.diff,
                        "lo": scale * c.lo,
                        "hi": scale * c.hi,
                        "detectable": scale * c.detectable(),
                        "marked": c.marked,
                        "p_value": c.p_value,
                        "p_improve": c.p_improve,
                        "p_lo": c.p_lo,
                        "p_hi": c.p_hi,
                        "n_x": c.n_x,
                        "n_y": c.n_y,
                        "paired": c.paired_runs and c.paired_items,
                    }
                )
    cols = [
        "method", "reference", "task", "task_label", "column", "diff", "lo", "hi", "detectable", "marked",
        "p_value", "p_improve", "p_lo", "p_hi", "n_x", "n_y", "paired",
    ]  # fmt: skip
    return pd.DataFrame(rows, columns=cols)


def comparison_table(cmp: pd.DataFrame, title: str, what: str, unit: str, digits: int = 1) -> Table:
    """Rows "X − reference", columns task · column: Δ [95 %] (✱ where the interval excludes 0,
    ✱✱ where it also survives Benjamini-Hochberg at FDR_Q over the table's comparisons),
    P(X better) [95 %]; a last row gives each column's median detectable difference."""
    if cmp.empty:
        return Table(title, what, pd.DataFrame(columns=["comparison"]), [])
    cmp = cmp.assign(fdr=cmp["marked"] & stats.benjamini_hochberg(cmp["p_value"], FDR_Q))
    labels = task_labels(cmp)
    heads = {
        (t, c): f"{labels.get(t, t)} · {c}" if c else labels.get(t, t)
        for t, c in dict.fromkeys(zip(cmp["task"], cmp["column"], strict=True))
    }
    rows = []
    for (m, r), g in cmp.groupby(["method", "reference"], sort=False):
        row = {"comparison": f"`{m}` − `{r}`"}
        for x in g.itertuples():
            ci = f"[{fmt_num(x.lo, digits)}, {fmt_num(x.hi, digits)}]".replace("-", "−")
            mark = FDR_MARK if x.fdr else COMPARE_MARK if x.marked else ""
            row[heads[(x.task, x.column)]] = (
                f"{fmt_diff(x.diff, digits)} {ci}{mark} · P {x.p_improve:.2f} "
                f"[{x.p_lo:.2f}, {x.p_hi:.2f}] n={x.n_x}/{x.n_y}"
            )
        rows.append(row)
    det = {"comparison": f"detectable |Δ| ({unit}, 80 % power; median)"}
    for (t, c), h in heads.items():
        g = cmp[(cmp["task"] == t) & (cmp["column"] == c)]
        det[h] = fmt_num(float(np.nanmedian(g["detectable"])), digits)
    frame = pd.DataFrame([*rows, det], columns=["comparison", *heads.values()]).fillna(DASH)
    n_marked, n_fdr = int(cmp["marked"].sum()), int(cmp["fdr"].sum())
    foot = [
        f"{n_marked} of {len(cmp)} comparisons marked; {n_fdr} of them {FDR_MARK}, kept by "
        f"Benjamini-Hochberg at a {100 * FDR_Q:g} % false-discovery rate over the table's "
        f"{int(cmp['p_value'].notna().sum())} comparisons (on average at most "
        f"{100 * FDR_Q:g} % of the {FDR_MARK} marks are false). Were no two methods different, "
        f"about {(1 - COMPARE_LEVEL) * len(cmp):.1f} of the {len(cmp)} would be marked by chance. An "
        "unmarked one reads "
        '"no difference larger than the column\'s detectable |Δ|" (not "no difference").'
    ]
    return Table(title, what, frame, foot)


def _compare_what(quantity: str, items: str, better: str) -> str:
    return (
        f"Paired comparisons of {quantity}: Δ = X − the reference (`uniform`, the control; "
        f"`ground_truth`), mean over runs (seeds); 95 % interval from a stratified bootstrap over "
        f"seeds (a seed's runs of X and of the reference drawn together) then {items}, "
        f"{COMPARE_MARK} where it excludes 0 ({FALSE_POSITIVE_NOTE}), {FDR_MARK} where the "
        f"comparison also survives Benjamini-Hochberg at a {100 * FDR_Q:g} % false-discovery "
        "rate over all the table's comparisons. P = rliable's probability "
        f"of improvement ({better}) over pairs of runs, ties counted half, with its interval "
        "from the same replicates; n = runs of X / of the reference. The last row: the smallest "
        "|Δ| this table's seeds and items detect with 80 % power (1.96 + 0.84 bootstrap "
        "standard deviations of Δ), the median over its comparisons."
    )


def success_comparisons(
    runs: pd.DataFrame,
    items: Mapping[tuple[str, str], Items],
    ref: Reference,
    title: str,
    n_boot: int = N_BOOT,
) -> Table:
    """Every method's success against `uniform` and `ground_truth`, per task and split."""
    cmp = comparison_cells(runs, items, split_columns(runs), ref, scale=100.0, n_boot=n_boot)
    what = _compare_what(
        "success (percentage points)",
        "episodes (paired by environment seed)",
        "P(X's success > the reference's)",
    )
    return comparison_table(cmp, title, what, "points")


def his_comparisons(
    runs: pd.DataFrame,
    items: Mapping[tuple[str, str], Items],
    ref: Reference,
    title: str,
    n_boot: int = N_BOOT,
) -> Table:
    """Every labeller's HIS against `uniform` and `ground_truth`, per task (lower is better:
    a negative Δ is an improvement)."""
    cmp = comparison_cells(runs, items, [""], ref, higher_is_better=False, n_boot=n_boot)
    what = _compare_what(
        "HIS (steps; negative Δ = X closer to the human key states)",
        "trajectories (paired by demonstration)",
        "P(X's HIS < the reference's)",
    )
    return comparison_table(cmp, title, what, "steps", digits=2)
