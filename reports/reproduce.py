"""One paper table from the runs of its cells: `bench report --table N` and the end of
`bench reproduce --table N`. Reads runs only; writes `<out>/table<N>.md`.

The cells are bench.reproduce.expand's for (table, profile, seeds, tasks, methods); a run enters
the table when it finishes one of them (same identity: method, task, profile, seed, config_id,
policy; bench.reproduce.finished_cells), the newest per cell where several do. The table is laid
out by the functions of reports/tables.py (the paper beside ours, "—" where nothing ran); rows
the table names that have neither runs nor paper values are added as "—" rows, and the caption
counts the cells not run yet. With two seeds or more per cell, a second table gives each cell's
across-seed spread (mean, 95 % bootstrap interval over seeds, min–max) and every row's IQM across
tasks with its stratified bootstrap interval (reports/stats.py).
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from bench.io import atomic_write_text
from bench.policies.registry import DEFAULT_POLICY
from bench.reproduce import Cell, TableSpec, cell_key, expand, get_table, run_keys
from reports import stats, tables
from reports.reference import PAPER_LABEL, Reference, load_reference
from reports.runs import RUN_KEY_TAGS, RunSource, fill_episode_counts
from reports.tables import DASH, N_BOOT, Table


def cell_runs(runs: pd.DataFrame, cells: Sequence[Cell]) -> pd.DataFrame:
    """The FINISHED runs that finish one of `cells` (newest per cell), with a `cell` column
    (bench.reproduce.cell_key / run_keys: the match `bench reproduce` skips cells by)."""
    want = {cell_key(c): c for c in cells}
    if runs.empty:
        return runs.assign(cell=pd.Series(dtype=object))
    df = runs[runs["status"] == "FINISHED"].sort_values("start_time", kind="stable")
    keep: dict[Cell, int] = {}
    for i, r in df.iterrows():
        tags = {k: str(r[k]) for k in RUN_KEY_TAGS if k in r}
        for k in run_keys(tags):
            c = want.get(k)
            if c is not None:
                keep[c] = i  # the newest wins (sorted by start time)
    out = df.loc[list(keep.values())].copy()
    out["cell"] = list(keep.keys())
    return out


def missing_text(cells: Sequence[Cell], used: pd.DataFrame) -> str:
    """'Not run yet: 3 of 12 cells (awe · PickCube seeds 1, 2; …).' or 'Every cell has run.'"""
    done = set(used["cell"]) if "cell" in used else set()
    todo = [c for c in cells if c not in done]
    if not todo:
        return f" All {len(cells)} cells of this command have a FINISHED run."
    groups: dict[tuple, list[int]] = {}
    for c in todo:
        groups.setdefault((c.policy, c.method, c.task, c.num_demos), []).append(c.seed)
    items = [
        f"{'' if p == 'cotpc' else p + ' + '}`{m}` · {t}"
        + (f" · {n} demos" if n else "")
        + f" (seed {', '.join(map(str, s))})"
        for (p, m, t, n), s in groups.items()
    ]
    more = f"; … {len(items) - 12} more" if len(items) > 12 else ""
    return (
        f" Not run yet: {len(todo)} of {len(cells)} cells of this command ({DASH} where a table "
        f"cell has none): {'; '.join(items[:12])}{more}."
    )


def with_expected_rows(
    table: Table, methods: Sequence[str], ref: Reference, reorder: bool = True
) -> Table:
    """`table` with a "—" row for every row name (`methods`) it lacks; with `reorder`, rows in
    the report's method order, else the missing rows last."""
    frame = table.frame
    have = {str(m) for m in frame["method"]} if len(frame) else set()
    absent = [m for m in methods if tables.row_label(m) not in have]
    if not absent:
        return table
    if not reorder:
        cols = list(frame.columns)
        extra = [{c: tables.row_label(m) if c == "method" else DASH for c in cols} for m in absent]
        table.frame = pd.concat([frame, pd.DataFrame(extra, columns=cols)], ignore_index=True)
        return table
    groups: list[list[dict]] = []
    for rec in frame.to_dict("records"):
        if str(rec["method"]).startswith("↳") and groups:
            groups[-1].append(rec)
        else:
            groups.append([rec])
    cols = list(frame.columns)
    groups += [[{c: tables.row_label(m) if c == "method" else DASH for c in cols}] for m in absent]
    order = tables.method_order(sorted({_method_of(g[0]["method"]) for g in groups}), ref)
    groups.sort(key=lambda g: order.index(_method_of(g[0]["method"])))
    rows = [r for g in groups for r in g]
    table.frame = pd.DataFrame(rows, columns=cols)
    return table


def _method_of(label: str) -> str:
    return str(label).split("`")[1] if "`" in str(label) else str(label)


# ---- layouts --------------------------------------------------------------------------------

# (spec, the cells' runs, the rows' methods, source, reference, n_boot, profile) -> tables
Layout = Callable[[TableSpec, pd.DataFrame, list[str], RunSource, Reference, int, str], list[Table]]


def _title(spec: TableSpec) -> str:
    return f"Table {spec.number} — {spec.title}"


def _success(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    from reports.build import episode_items

    t, _ = tables.success_table(used, ref, _title(spec), spec.ref_tables, methods, n_boot=n_boot)
    cmp = tables.success_comparisons(
        used, episode_items(used, source), ref, "Paired comparisons", n_boot
    )
    reached = tables.reached_table(used, ref, "Sub-goals reached (%)", methods, n_boot)
    more = [reached] if reached is not None else []
    if used["seed"].nunique() < 2:
        return [t, cmp, *more]
    iq = tables.iqm_tables(used, ref, "Across tasks — IQM of success (%)", n_boot=n_boot)
    return [t, cmp, *iq, *more]


def _his(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    """HIS, its paired comparisons, then key-state precision and HIS at matched K (Tables <N>b,
    <N>c) of the same runs."""
    from reports.build import his_items, per_traj_keys

    keyed = his_items(used, source)
    items = {rid: v for rid, (_, v) in keyed.items()}
    t, _ = tables.his_table(
        used, ref, _title(spec), spec.ref_tables[0], methods, n_boot=n_boot, per_traj=items
    )
    cmp = tables.his_comparisons(
        used, {(rid, ""): v for rid, v in keyed.items()}, ref, "Paired comparisons", n_boot
    )
    keys = per_traj_keys(used, source) if len(used) else {}
    return [
        t,
        cmp,
        *tables.keys_tables(used, ref, str(spec.number), methods, n_boot=n_boot, per_traj=keys),
    ]


def _baselines(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    return [tables.baselines_table(used, ref, _title(spec), n_boot)]


def _dt_table(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    return [tables.dt_table(used, ref, _title(spec), n_boot)]


def _concepts(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    return [tables.concepts_table(used, ref, _title(spec), n_boot)]


def _concept_rates(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    return [tables.concept_rates_table(used, ref, _title(spec))]


def _scaling(spec, used, methods, source, ref, n_boot, profile) -> list[Table]:
    """Table 6: one row per (method, training-set size), columns task × split."""
    from bench.profiles import get_profile
    from bench.tasks import get_task

    n0 = get_profile(profile).num_demos
    sizes = [n or n0 for n in spec.sizes(profile)]
    df = used.assign(variant=[f"{c.num_demos or n0} demos" for c in used["cell"]])
    cells = tables.success_cells(df, n_boot=n_boot)
    columns = [((t, s), f"{t} · {s}") for t in spec.tasks for s in get_task(t).splits]
    ours = {
        (r.method, r.variant, r.task, r.split): (
            tables.fmt_interval(r.mean, r.lo, r.hi, r.n, 1, r.marks),
            r.mean,
        )
        for r in cells.itertuples()
    }
    rows = [(m, f"{n} demos") for m in methods for n in sizes]
    frame = tables.interleaved(columns, rows, ours, {}, digits=1)
    what = (
        f"CoTPC success (%) on InfoCon key states by training-set size: {spec.sizes_text(profile)}; "
        "mean over runs (seeds), 95 % interval (bootstrap over seeds then episodes; Wilson for one "
        "run), n = runs. The paper's Table 6 values are not in reports/reference/, so there is no "
        f"{PAPER_LABEL} row."
    )
    used_runs = used.drop(columns="cell")
    # each size is its own demo set by design: no "off the majority set" marks here
    text = tables.caption(used_runs, what).replace(tables.DATA_MARK, "") + (
        " Each row trains on its own demo set (the smaller sets are the larger's first seeds)."
    )
    notes = [n for n in tables.provenance(used_runs) if not n.startswith(tables.DATA_MARK)]
    return [Table(_title(spec), text, frame, notes, list(used["run_id"]))]


LAYOUTS: dict[str, Layout] = {
    "success": _success,
    "his": _his,
    "concepts": _concepts,
    "concept_rates": _concept_rates,
    "scaling": _scaling,
    "baselines": _baselines,
    "dt": _dt_table,
}
# layout -> (metric, quantity shown, scale) of the across-seed table; None: success per split
SEED_METRICS: dict[str, tuple[str, str, float] | None] = {
    "success": None,
    "scaling": None,
    "baselines": None,
    "dt": None,
    "his": ("his", "HIS", 1.0),
    "concepts": ("concepts/activated", "activated concepts", 1.0),
}


POLICY_LAYOUTS = ("baselines", "dt")  # rows named by tables.policy_row(policy, method)


def _row_name(c: Cell) -> str:
    """A cell's row: the labeller for CoTPC's tables, `policy · labeller` (or the policy alone
    without key states) where the table compares policies."""
    return c.method if c.policy == DEFAULT_POLICY else tables.policy_row(c.policy, c.method)


# ---- across seeds -------------------------------------------------------------------------------


def _seed_values(used: pd.DataFrame, layout: str) -> list[tuple[str, str, str, np.ndarray]]:
    """(row, task, quantity, per-run values) for every cell of the table."""
    groups: dict[tuple[str, str], pd.DataFrame] = {}
    for c, (_, r) in zip(used["cell"], used.iterrows(), strict=True):
        row = _row_name(c) + (f" · {c.num_demos} demos" if c.num_demos else "")
        groups.setdefault((row, c.task), []).append(r)  # type: ignore[arg-type]
    frames = {k: pd.DataFrame(v) for k, v in groups.items()}
    metric = SEED_METRICS.get(layout)
    quantities = (
        [(metric[0], metric[1], metric[2])]
        if metric
        else [(f"success_once/{s}", f"success % · {s}", 100.0) for s in tables.split_columns(used)]
    )
    out = []
    for (row, task), g in frames.items():
        for col, name, scale in quantities:
            if col in g and g[col].notna().any():
                out.append((row, task, name, scale * g[col].dropna().to_numpy(float)))
    return out


def _mean_ci(mean: float, lo: float, hi: float) -> str:
    ci = f" [{tables.fmt_num(lo, 2)}, {tables.fmt_num(hi, 2)}]" if np.isfinite(lo) else ""
    return tables.fmt_num(mean, 2) + ci


def seeds_table(used: pd.DataFrame, layout: str, n_boot: int = N_BOOT) -> Table | None:
    """Each cell's spread over seeds, and each row's IQM across tasks (stratified bootstrap);
    None when no cell has two seeds (or the layout has no per-run quantity)."""
    if layout == "concept_rates" or used.empty:
        return None
    vals = _seed_values(used, layout)
    if not any(len(v) >= 2 for *_, v in vals):
        return None
    rows = []
    for row, task, q, v in vals:
        rows.append(
            {
                "row": f"`{row}`",
                "task": task,
                "quantity": q,
                "n": str(len(v)),
                "mean [95 % over seeds]": _mean_ci(*stats.bootstrap_mean(v, n_boot=n_boot)),
                "min – max": f"{tables.fmt_num(v.min(), 2)} – {tables.fmt_num(v.max(), 2)}",
            }
        )
    per_row: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for row, task, q, v in vals:
        per_row.setdefault((row, q), {})[task] = v
    for (row, q), by_task in per_row.items():
        per_task = list(by_task.values())
        iqm = stats.iqm_stratified_bootstrap(per_task, n_boot=n_boot)
        rows.append(
            {
                "row": f"`{row}`",
                "task": f"IQM over {len(per_task)} task(s): {', '.join(sorted(by_task))}",
                "quantity": q,
                "n": str(sum(len(v) for v in per_task)),
                "mean [95 % over seeds]": _mean_ci(*iqm),
                "min – max": DASH,
            }
        )
    what = (
        "Across seeds: each cell's mean over its runs (seeds) with a 95 % percentile bootstrap "
        "interval over the seeds only (episodes and trajectories not resampled) and its min – max; "
        "an IQM row pools every (task, seed) value of a row over the tasks it names (rows over "
        "different tasks do not compare), interval by rliable's stratified "
        "bootstrap (seeds resampled within each task). Scales differ between tasks (HIS is in "
        "steps), so an IQM of HIS mixes them."
    )
    return Table("Across seeds", what, pd.DataFrame(rows), [])


# ---- the report -----------------------------------------------------------------------------------


def build_table(
    spec: TableSpec,
    cells: Sequence[Cell],
    runs: pd.DataFrame,
    source: RunSource,
    ref: Reference,
    profile: str,
    n_boot: int = N_BOOT,
) -> list[Table]:
    """The table (and, with seeds, its across-seed table) from `runs` (reports/runs.py frame)."""
    used = cell_runs(runs, cells)
    methods = list(dict.fromkeys(c.method for c in cells))
    main, *rest = LAYOUTS[spec.layout](spec, used, methods, source, ref, n_boot, profile)
    if spec.layout in ("success", "his", "concepts"):
        main = with_expected_rows(main, methods, ref)
    elif spec.layout in POLICY_LAYOUTS:
        rows = list(dict.fromkeys(tables.policy_row(c.policy, c.method) for c in cells))
        main = with_expected_rows(main, rows, ref, reorder=False)
    main.caption += missing_text(cells, used)
    seeds = seeds_table(used, spec.layout, n_boot) if len(used) else None
    return [main, *rest, *([seeds] if seeds else [])]


def command(table: int, profile: str, seeds: int, tasks, methods) -> str:
    parts = ["bench reproduce", f"--table {table}", f"--profile {profile}", f"--seeds {seeds}"]
    if tasks:
        parts.append(f"--tasks {','.join(tasks)}")
    if methods:
        parts.append(f"--methods {','.join(methods)}")
    return " ".join(parts)


def write_table_report(
    table: int,
    profile: str,
    seeds: int,
    tasks: Sequence[str] | None,
    methods: Sequence[str] | None,
    workdir: Path,
    tracking_uri: str | None,
    out: Path,
    n_boot: int = N_BOOT,
) -> Path:
    """Write `<out>/table<N>.md` for the cells of (table, profile, seeds, tasks, methods)."""
    from bench.tracking import default_tracking_uri, redact

    spec = get_table(table)
    cells = expand(spec, profile, seeds, tasks, methods)
    uri = tracking_uri or default_tracking_uri(Path(workdir))
    ref = load_reference()
    with RunSource(uri, f"tags.profile = '{profile}'") as source:
        runs = source.load()
        if len(runs):
            runs = fill_episode_counts(runs[runs["kind"].isin(["run", "label"])], source)
        parts = build_table(spec, cells, runs, source, ref, profile, n_boot)
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    head = (
        f"# Table {spec.number} — {spec.title}\n\nGenerated {now} from `{redact(uri)}` by "
        f"`bench report --table {table}` for the cells of `{command(table, profile, seeds, tasks, methods)}`"
        f" ({len(cells)} cells). Rows labelled *{PAPER_LABEL}* are the InfoCon paper's values, "
        "for comparison only; every other number comes from the tracked runs of these cells.\n"
    )
    path = Path(out) / f"table{table}.md"
    atomic_write_text(path, "\n".join([head, *(t.markdown() for t in parts)]))
    return path
