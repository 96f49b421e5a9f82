"""Paper tables as data: what `bench reproduce --table N` runs, and what it costs.

One `TableSpec` per table of the InfoCon paper that the report lays out (1-9) says which rows
it has — (policy, labeller) pairs, or every registered labeller but the ablation presets — over
which tasks, whether its cells are full runs (demos → labels → policy → ManiSkill evaluation) or
label-only runs (labels + HIS; the HIS and concept tables), and, for Table 6, which
training-set sizes. `expand` turns a table into `Cell`s for a profile, seeds and an optional
subset of tasks / methods; sweeps/grid.py runs the cells as an Optuna grid study and
reports/reproduce.py lays the table out from their runs. Nothing in this module runs anything.

Cells and runs. A cell is (policy, method, task, seed, num_demos, kind) and `Cell.spec`, the
`RunSpec` a `bench run` / `bench label` with the same arguments resolves (bench/spec.py),
resolved once when the cell is made (`Cell.at`); past that, nothing looks a name up. A cell
is *finished* when the tracking store holds a FINISHED run of that method, task, profile and
seed whose ids match the spec's, whatever commit made it: a run cell needs a run of kind `run`
and the spec's `config_id` (and policy); a label cell is satisfied by kind `label` or `run` of
its `label_id` (a full run labels and scores HIS too). `cell_key` and `run_keys` are the one
definition of that match (here and in reports/reproduce.py); runs that predate resolved ids
(no `spec` tag) match nothing until `bench migrate` gives them theirs.

Seeds. `--seeds S` gives seeds 0..S-1. A label-only cell of a labeller whose labels do not
depend on the seed (the label cache key is the same for every seed: no seeded fit, no seed
field — awe, ground_truth, last_state, uniform, ...) is one cell at the first seed: further
seeds would be the same labels scored again.

Policies. Tables 7 and 8 name policies other than CoTPC (`bc`, `dt`, `dt_keys`), served by the
policy registry (bench/policies/, `registered_policies()`); a table naming a policy the
registry lacks is refused, naming what is missing. A policy without key states pairs with the
labeller `none` and has one cell per seed like any run.
"""

from __future__ import annotations

import dataclasses
import heapq
import statistics
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from bench.errors import BenchError
from bench.policies.registry import DEFAULT_POLICY, NO_LABELS

if TYPE_CHECKING:
    from bench.labelling import LabellerSpec
    from bench.spec import RunSpec

KINDS = ("run", "label")
# The paper's tasks, in its column order.
PAPER_TASKS = ("PickCube", "StackCube", "TurnFaucet", "PegInsertion")
TABLE1_METHODS = ("last_state", "awe", "llm_clip", "ground_truth", "infocon")
PAPER_NUM_DEMOS = 500  # the paper's training-set size (its `paper` profile)


def registered_policies() -> tuple[str, ...]:
    """The policies a cell may name: the policy registry's (bench/policies/)."""
    from bench.policies.registry import registry

    return tuple(registry())


@dataclass(frozen=True)
class Row:
    """One row of a table: a policy trained on one labeller's key states."""

    method: str
    policy: str = DEFAULT_POLICY


@dataclass(frozen=True)
class EveryLabeller:
    """Rows: every registered labeller (policy CoTPC) but the ablation presets
    (`register(ablation_of=...)`) and rows the paper has not (`paper_row=False`), read from the
    registry at expansion time."""

    def rows(self) -> tuple[Row, ...]:
        from bench.labelling import registry

        return tuple(
            Row(m) for m, spec in registry().items() if not spec.ablation_of and spec.paper_row
        )


@dataclass(frozen=True)
class AblationsOf:
    """Rows: a labeller, then its registered ablation presets (`register(ablation_of=...)`)
    that are rows of the paper's (`paper_row`)."""

    method: str

    def rows(self) -> tuple[Row, ...]:
        from bench.labelling import ablations, registry

        names = (self.method, *ablations().get(self.method, []))
        return tuple(Row(m) for m in names if registry()[m].paper_row)


@dataclass(frozen=True)
class TableSpec:
    """One paper table: its rows, tasks, cell kind and layout (reports/reproduce.py)."""

    number: int
    title: str
    kind: str  # "run": demos → labels → policy → evaluation; "label": labels + HIS only
    rows: tuple[Row, ...] | EveryLabeller | AblationsOf
    # how reports/reproduce.py lays it out (a key of its LAYOUTS)
    layout: str
    ref_tables: tuple[str, ...] = ("main",)  # reference CSV `table` values beside ours
    tasks: tuple[str, ...] = PAPER_TASKS
    # Table 6: the paper's training-set sizes (at its 500-demo budget); other profiles scale
    # them by profile.num_demos / 500. () = the profile's own demo set.
    demo_sizes: tuple[int, ...] = ()
    splits: tuple[str, ...] = ()  # the splits the table shows (() = every split of the task)
    note: str = ""

    def resolved_rows(self) -> tuple[Row, ...]:
        return self.rows if isinstance(self.rows, tuple) else self.rows.rows()

    def sizes(self, profile: str) -> tuple[int | None, ...]:
        """Demo-set sizes of the cells at `profile` (None: the profile's own set)."""
        if not self.demo_sizes:
            return (None,)
        from bench.profiles import get_profile

        n = get_profile(profile).num_demos
        out = [max(1, round(s * n / PAPER_NUM_DEMOS)) for s in self.demo_sizes]
        return tuple(dict.fromkeys(None if s == n else s for s in out))

    def sizes_text(self, profile: str) -> str:
        """'200/500/800 (the paper's)' or '40/100/160 (scaled from the paper's 200/500/800 …)'."""
        if not self.demo_sizes:
            return ""
        from bench.profiles import get_profile

        n = get_profile(profile).num_demos
        sizes = "/".join(str(s or n) for s in self.sizes(profile))
        paper = "/".join(map(str, self.demo_sizes))
        if n == PAPER_NUM_DEMOS:
            return f"{sizes} demos (the paper's)"
        return (
            f"{sizes} demos (scaled: the paper's {paper} at its {PAPER_NUM_DEMOS}-demo budget × "
            f"{n}/{PAPER_NUM_DEMOS}, this profile's demo count)"
        )


TABLES: dict[int, TableSpec] = {
    t.number: t
    for t in (
        TableSpec(
            1,
            "Success rate (%): CoTPC on each labeller's key states",
            "run",
            EveryLabeller(),
            "success",
            note="every registered labeller but the InfoCon ablation presets, controls included",
        ),
        TableSpec(
            2,
            "HIS: key states vs the human-defined ones (label-only)",
            "label",
            EveryLabeller(),
            "his",
            note="every registered labeller but the InfoCon ablation presets",
        ),
        TableSpec(
            3,
            "Ablations: success rate (%)",
            "run",
            AblationsOf("infocon"),
            "success",
            ("ablation", "main"),
        ),
        TableSpec(
            4,
            "Ablations: HIS (label-only)",
            "label",
            AblationsOf("infocon"),
            "his",
            ("ablation",),
        ),
        TableSpec(
            5,
            "Activated concepts with and without reconstruction pretraining (label-only)",
            "label",
            (Row("infocon"), Row("infocon_no_pretrain")),
            "concepts",
        ),
        TableSpec(
            6,
            "Training-set size: CoTPC success (%) on InfoCon key states",
            "run",
            (Row("infocon"),),
            "scaling",
            demo_sizes=(200, 500, 800),
            note="the smaller demo sets are the larger ones' first seeds (nested)",
        ),
        TableSpec(
            7,
            "Key-state-free baselines beside CoTPC: seen success (%)",
            "run",
            (Row(NO_LABELS, "bc"), Row(NO_LABELS, "dt"), *(Row(m) for m in TABLE1_METHODS)),
            "baselines",
            ("extra_baselines", "main"),
            splits=("seen",),
        ),
        TableSpec(
            8,
            "Decision Transformer with key states: success (%)",
            "run",
            (Row(NO_LABELS, "dt"), Row("ground_truth", "dt_keys"), Row("infocon", "dt_keys")),
            "dt",
        ),
        TableSpec(
            9,
            "Per-concept activation rate (%) of InfoCon (label-only)",
            "label",
            (Row("infocon"),),
            "concept_rates",
        ),
    )
}


def get_table(number: int) -> TableSpec:
    if number not in TABLES:
        raise BenchError(
            f"unknown table {number}; valid tables: {', '.join(map(str, TABLES))} "
            "(the InfoCon paper's, as the report lays them out)"
        )
    return TABLES[number]


# ---- cells ---------------------------------------------------------------------------------


@dataclass(frozen=True, order=True, kw_only=True)
class Cell:
    """One run a table needs: `bench run` (kind run) or `bench label` (kind label) with these
    names, and `spec`, the `RunSpec` they resolve to at the table's profile. Made by `Cell.at`
    (the one resolution, at the edge: `expand`, or a stored grid read back); the names are the
    cell's identity and stored form (`to_dict`), the spec is what everything past the edge reads.
    """

    policy: str = DEFAULT_POLICY
    method: str
    task: str
    seed: int
    num_demos: int | None = None  # None: the profile's own demo set
    kind: str = "run"
    spec: RunSpec = field(compare=False, repr=False)

    @classmethod
    def at(
        cls,
        profile: str,
        *,
        method: str,
        task: str,
        seed: int,
        policy: str = DEFAULT_POLICY,
        num_demos: int | None = None,
        kind: str = "run",
    ) -> Cell:
        """The cell of these names at `profile`, its spec resolved (BenchError on bad names)."""
        from bench.spec import resolve

        spec = resolve(
            method,
            task,
            profile,
            policy=policy if kind == "run" else None,
            seed=seed,
            num_demos=num_demos,
        )
        return cls(
            policy=policy,
            method=spec.method,
            task=spec.task.name,
            seed=seed,
            num_demos=num_demos,
            kind=kind,
            spec=spec,
        )

    @property
    def key(self) -> str:
        """Stable text id (the grid study's parameter value): 'label/cotpc/awe/PickCube/s0'."""
        n = f"/n{self.num_demos}" if self.num_demos is not None else ""
        return f"{self.kind}/{self.policy}/{self.method}/{self.task}/s{self.seed}{n}"

    @property
    def profile(self) -> str:
        return self.spec.profile.name

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "spec"}

    @classmethod
    def from_dict(cls, d: Mapping, profile: str) -> Cell:
        return cls.at(profile, **d)


def split_names(items: Sequence[str] | None) -> list[str] | None:
    """['PickCube,StackCube', 'TurnFaucet'] -> ['PickCube', 'StackCube', 'TurnFaucet'] (None if empty)."""
    out = [n.strip() for it in items or [] for n in it.split(",") if n.strip()]
    return out or None


def check_policies(spec: TableSpec, rows: Sequence[Row]) -> None:
    """BenchError (exit 2) naming the policies `rows` need that are not registered."""
    have = registered_policies()
    missing = sorted({r.policy for r in rows} - set(have))
    if missing:
        raise BenchError(
            f"Table {spec.number} needs polic{'y' if len(missing) == 1 else 'ies'} "
            f"{', '.join(missing)}, not registered (the policy registry, issue 13); "
            f"registered: {', '.join(have)}"
        )


def _subset(kind: str, asked: Sequence[str] | None, valid: Sequence[str]) -> list[str]:
    if not asked:
        return list(valid)
    bad = [a for a in asked if a not in valid]
    if bad:
        raise BenchError(f"{kind} {', '.join(bad)} not in this table; valid: {', '.join(valid)}")
    return [v for v in valid if v in asked]


def seed_matters(labeller: LabellerSpec | None) -> bool:
    """Do this labeller's labels depend on the run seed? (Its label cache key changes with it:
    labellers whose fit is seeded, Labeller.uses_seed, and those with a seed field, which the
    run seed fills; bench.pipeline.label_key.) None: a policy without key states."""
    if labeller is None:
        return False  # no labels to vary
    cls = labeller.cls
    return cls.uses_seed() or "seed" in {f.name for f in dataclasses.fields(cls.Config)}


def expand(
    spec: TableSpec,
    profile: str,
    seeds: int = 3,
    tasks: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
) -> list[Cell]:
    """The table's cells at `profile` for seeds 0..seeds-1, in row, task, size, seed order.

    `tasks` / `methods` restrict the table to a subset (names outside it: BenchError, the
    valid ones named). Policies that are not registered: BenchError (check_policies).
    """
    from bench.labelling import get_spec
    from bench.profiles import get_profile
    from bench.tasks import get_task

    get_profile(profile)
    if seeds < 1:
        raise BenchError(f"--seeds must be >= 1, got {seeds}")
    rows = spec.resolved_rows()
    check_policies(spec, rows)
    names = list(dict.fromkeys(r.method for r in rows))
    keep = set(_subset("method(s)", methods, names))
    rows = tuple(r for r in rows if r.method in keep)
    task_names = [get_task(t).name for t in tasks] if tasks else None
    cells = []
    for row in rows:
        labeller = None if row.method == NO_LABELS else get_spec(row.method)
        one_seed = spec.kind == "label" and not seed_matters(labeller)
        for task in _subset("task(s)", task_names, spec.tasks):
            for n in spec.sizes(profile):
                for seed in range(1 if one_seed else seeds):
                    cells.append(
                        Cell.at(
                            profile,
                            policy=row.policy,
                            method=row.method,
                            task=task,
                            seed=seed,
                            num_demos=n,
                            kind=spec.kind,
                        )
                    )
    return cells


def demo_sets(cells: Iterable[Cell], profile: str) -> list[tuple[str, int]]:
    """(task, demo count) of every demo set the cells use, largest first per task, so that
    preparing them in this order cuts the smaller sets from the larger (nested, no simulation)."""
    from bench.profiles import get_profile

    n0 = get_profile(profile).num_demos
    sets = {(c.task, c.num_demos or n0) for c in cells}
    return sorted(sets, key=lambda tn: (tn[0], -tn[1]))


# ---- identity: when is a cell finished -----------------------------------------------------


def cell_key(cell: Cell) -> tuple[str, ...]:
    """What a FINISHED run must carry to finish `cell` (`run_keys`): kind, policy (run cells),
    method, task, profile, seed and the spec's `config_id` (run) or `label_id` (label)."""
    spec = cell.spec
    base = (spec.method, spec.task.name, spec.profile.name, str(cell.seed))
    if cell.kind == "run":
        return ("run", cell.policy, *base, spec.config_id)
    return ("label", "", *base, spec.label_id)


def run_keys(tags: Mapping[str, str]) -> list[tuple[str, ...]]:
    """The `cell_key`s a FINISHED run with these tags satisfies: a run of kind `run` finishes
    its run cell and the label cell of its labels; one of kind `label` its label cell. Runs
    without the current `spec` tag (ids of an older scheme) satisfy none."""
    from bench.spec import TAG_LABEL_ID, TAG_SPEC, spec_version

    if tags.get(TAG_SPEC) != spec_version():
        return []
    kind = tags.get("kind", "")
    base = tuple(tags.get(k, "") for k in ("method", "task", "profile", "seed"))
    keys = []
    if kind == "run":
        keys.append(("run", tags.get("policy") or DEFAULT_POLICY, *base, tags.get("config_id", "")))
    if kind in KINDS and tags.get(TAG_LABEL_ID):
        keys.append(("label", "", *base, tags[TAG_LABEL_ID]))
    return keys


def finished_cells(cells: Iterable[Cell], records: Iterable) -> dict[Cell, str]:
    """cell -> run id of a FINISHED run that finishes it, for the cells that have one.

    `records`: bench.tracking.RunRecord (run_id, tags) of FINISHED runs (any profile); given
    runs of another status (KILLED, FAILED), the cells those runs were attempts of."""
    by_key: dict[tuple, str] = {}
    for r in records:
        for k in run_keys(r.tags):
            by_key.setdefault(k, r.run_id)
    out = {}
    for c in cells:
        rid = by_key.get(cell_key(c))
        if rid is not None:
            out[c] = rid
    return out


def unmigrated(records: Iterable) -> int:
    """How many of `records` carry ids of the scheme before bench/spec.py (`bench migrate`)."""
    from bench.spec import TAG_SPEC, spec_version

    return sum(
        r.tags.get(TAG_SPEC) != spec_version() and r.tags.get("kind") in KINDS for r in records
    )


# ---- cost estimates ------------------------------------------------------------------------


@dataclass(frozen=True)
class Cost:
    seconds: float
    source: str


# Seconds per cell on this project's 2-core CPU with one torch thread per process (two cells
# sharing the machine), keyed (profile, kind) with per-labeller entries (an ablation preset
# costs what the labeller it ablates does); a run cell costs its `run` entry plus its
# labeller's `label` entry. The tracking store's own FINISHED runs of the
# same (kind, method, task, profile) replace these (`estimate`). `paper` has none: its budgets
# are for a GPU.
_SMOKE = "measured: bench run/label --profile smoke, PickCube (issue 14)"
_QUICK_RUNS = "measured: quick label runs on this machine, 2026-12-16 (0-7 s each)"
_INFOCON = (
    "measured: infocon quick fits in bench reproduce --table 2 --profile quick --workers 1, "
    "one thread (229-287 s each, PickCube and StackCube, 2026-12-16)"
)
_SEQNMF = "measured: seqnmf fits of 100 PickCube-length demos on a loaded machine, 2026-12-17"
PROFILE_COSTS: dict[tuple[str, str], dict[str, Cost]] = {
    ("smoke", "label"): {
        "*": Cost(5, _SMOKE),
        "llm_clip": Cost(10, _SMOKE),
    },
    ("smoke", "run"): {"*": Cost(15, _SMOKE + " (ground_truth: total_s 15 s)")},
    ("quick", "label"): {
        "*": Cost(5, _QUICK_RUNS),
        "infocon": Cost(255, _INFOCON),
        "llm_clip": Cost(
            370,
            "measured: bench reproduce --table 2 --profile quick --workers 1 "
            "(PickCube 222 s, StackCube 525 s, 2026-12-16)",
        ),
        "seqnmf": Cost(15, _SEQNMF + " (150 iterations: 14.5 s)"),
    },
    ("quick", "run"): {
        "*": Cost(
            950,
            "measured: CoTPC quick (chunks, 6000 x 64) StackCube ground_truth runs, total_s "
            "910 s and 978 s at one thread beside two other runs, 2026-12-18",
        )
    },
    ("cpu", "label"): {
        "*": Cost(5, _QUICK_RUNS),
        "infocon": Cost(
            790,
            "measured: the infocon cell of bench reproduce --table 1 --profile cpu --workers 2 "
            "(time/label_s 790 s, one thread beside another cell, StackCube, 2026-12-17)",
        ),
        "llm_clip": Cost(260, "scaled: smoke's 10.3 s for 4 demos × 100 demos (not timed)"),
        "seqnmf": Cost(31, _SEQNMF + " (300 iterations: 30.5 s)"),
    },
    ("cpu", "run"): {
        "*": Cost(
            1680,
            "measured: the last_state cell of bench reproduce --table 1 --profile cpu --workers 2 "
            "(StackCube, 2026-12-17: train 1159 s at one thread beside another cell, eval 523 s "
            "of 100 + 200 episodes); cells beside other heavy jobs took 3300-3500 s",
        )
    },
}
DEMOS_PER_MIN = Cost(134, "measured: bench demos --task StackCube --num 300 --workers 2 (134 s)")
WORKER_START = Cost(
    60, "measured: spawned workers ready after 57 s (issue 14's smoke grid, 2 cores under load)"
)


def profile_cost(cell: Cell) -> Cost | None:
    """The committed cost of a cell at its profile (PROFILE_COSTS), None where none is known."""
    profile, labeller = cell.profile, cell.spec.labeller
    label = PROFILE_COSTS.get((profile, "label"))
    if label is None:
        return None
    if labeller is None:  # a policy without key states: no labeller to fit
        lab = Cost(0, "")
    else:
        base = labeller.ablation_of
        lab = label.get(cell.method) or label.get(base) or label["*"]
    if cell.kind == "label":
        return lab
    run = PROFILE_COSTS.get((profile, "run"), {}).get("*")
    if run is None:
        return None
    scale = cell.num_demos / cell.spec.profile.num_demos if cell.num_demos else 1.0
    src = run.source if cell.policy == DEFAULT_POLICY else f"CoTPC's, {run.source}"
    return Cost(run.seconds + lab.seconds * scale, src)


def _cost_key(key: tuple[str, ...]) -> tuple[str, ...]:
    """A `cell_key` without its seed (all seeds of a configuration cost alike)."""
    return key[:5] + key[6:]


def measured_costs(records: Iterable, profile: str) -> dict[tuple, float]:
    """_cost_key -> median seconds of the store's FINISHED runs of that configuration at
    `profile` (same kind, policy, method, task and id: a changed recipe is not a measurement
    of today's). A full run costs its own kind only (its labelling is part of its seconds)."""
    seen: dict[tuple, list[float]] = {}
    for r in records:
        t = r.tags
        if t.get("profile") == profile and r.seconds:
            keys = [k for k in run_keys(t) if k[0] == t.get("kind")]
            for k in keys:
                seen.setdefault(_cost_key(k), []).append(r.seconds)
    return {k: statistics.median(v) for k, v in seen.items()}


@dataclass(frozen=True)
class Parts:
    """A cost composed from the store's runs of other configurations at the same profile (no
    overrides, the profile's demo count, today's spec): the policy's part (train + evaluation:
    a run's seconds less its labelling and demo generation) per (policy, task), and a
    labeller's fit per method (runs and label runs whose labels were not a cache hit); medians,
    with how many runs each."""

    policy: dict[tuple[str, str], tuple[float, int]]
    label: dict[str, tuple[float, int]]

    @classmethod
    def of(cls, records: Iterable, profile: str) -> Parts:
        from bench.profiles import get_profile
        from bench.spec import TAG_SPEC, spec_version

        n = get_profile(profile).num_demos
        pol: dict[tuple[str, str], list[float]] = {}
        lab: dict[str, list[float]] = {}
        for r in records:
            t, m = r.tags, r.metrics
            ok = t.get("profile") == profile and t.get(TAG_SPEC) == spec_version()
            ok = ok and t.get("demo_set", "").endswith(f"-n{n}") and "time/label_s" in m
            if not ok or t.get("overrides", "{}") != "{}":
                continue
            if not m.get("labels/cached"):
                lab.setdefault(t.get("method", ""), []).append(m["time/label_s"])
            if t.get("kind") == "run" and r.seconds:
                rest = r.seconds - m["time/label_s"] - m.get("time/demos_s", 0.0)
                key = (t.get("policy") or DEFAULT_POLICY, t.get("task", ""))
                pol.setdefault(key, []).append(rest)
        med = lambda v: (statistics.median(v), len(v))  # noqa: E731
        return cls({k: med(v) for k, v in pol.items()}, {k: med(v) for k, v in lab.items()})

    def cost(self, cell: Cell) -> Cost | None:
        """The cell's composed cost, None where the store has no run of its policy and task
        (a run cell) or of its labeller (a label cell), or the cell has overrides or another
        demo count than its profile's."""
        if cell.spec.overrides or cell.num_demos not in (None, cell.spec.profile.num_demos):
            return None
        lab = self.label.get(cell.method)
        if cell.kind == "label":
            if lab is None:
                return None
            return Cost(lab[0], f"composed: this store's {cell.method} fits (median of {lab[1]})")
        pol = self.policy.get((cell.policy, cell.task))
        if pol is None:
            return None
        text = f"composed: this store's {cell.policy} runs on {cell.task} at {cell.profile}"
        text += f" (median {pol[0]:.0f} s without labelling, {pol[1]} runs)"
        if lab is not None:
            return Cost(pol[0] + lab[0], text + f" + {cell.method}'s fit (median of {lab[1]})")
        if cell.spec.labeller is None:
            return Cost(pol[0], text)
        committed = profile_cost(dataclasses.replace(cell, kind="label"))
        if committed is None:
            return None
        return Cost(
            pol[0] + committed.seconds, text + f" + its fit as committed ({committed.source})"
        )


@dataclass
class Estimate:
    """What `--dry-run` prints: per cell its cost and source, and the wall time for W workers."""

    cells: list[Cell]
    seconds: dict[Cell, float | None]
    source: dict[Cell, str]
    demo_seconds: float
    demo_note: str
    unknown: list[Cell] = field(default_factory=list)

    def wall(self, workers: int) -> float:
        """The known costs scheduled as `bench reproduce` queues them (queue_order: each next
        cell to the first free worker) on `workers` workers, plus demo generation (before the
        workers) and their start."""
        order = queue_order(self.cells, self.seconds)
        known = [s for s in (self.seconds.get(c) for c in order) if s is not None]
        loads = [0.0] * max(1, workers)  # a min-heap of worker loads
        for s in known:
            heapq.heapreplace(loads, loads[0] + s)
        start = WORKER_START.seconds if workers > 1 else 0.0
        return self.demo_seconds + start + (max(loads) if known else 0.0)


def queue_order(cells: Sequence[Cell], seconds: Mapping[Cell, float | None]) -> list[Cell]:
    """The order `bench reproduce` queues cells in: seed by seed (every row's seed 0 before any
    row's seed 1, so a table stopped part-way holds whole seeds, the unit its paired comparisons
    resample), and within a seed the longest first (`seconds`, unknown last: a shorter tail);
    ties in table order."""
    index = {c: i for i, c in enumerate(cells)}
    return sorted(cells, key=lambda c: (c.seed, -(seconds.get(c) or 0.0), index[c]))


def estimate(
    cells: Sequence[Cell],
    profile: str,
    records: Iterable = (),
    missing_demos: Sequence[tuple[str, int]] = (),
) -> Estimate:
    """Costs of the cells to run: the store's own measurement where it has one, else one
    composed from its runs of the same policy and task and of the same labeller (`Parts`),
    else the profile's committed cost (PROFILE_COSTS); demo sets to generate at DEMOS_PER_MIN."""
    records = list(records)
    measured = measured_costs(records, profile)
    parts = Parts.of(records, profile)
    secs: dict[Cell, float | None] = {}
    src: dict[Cell, str] = {}
    unknown = []
    for c in cells:
        m = measured.get(_cost_key(cell_key(c))) if measured else None
        if m is not None:
            secs[c], src[c] = m, "measured: this store's runs of the same configuration (median)"
            continue
        cost = parts.cost(c) or profile_cost(c)
        secs[c] = cost.seconds if cost else None
        src[c] = cost.source if cost else f"no measured cost at {profile}"
        if cost is None:
            unknown.append(c)
    n = sum(num for _, num in missing_demos)
    note = f"{n} demos to generate at {DEMOS_PER_MIN.seconds:.0f}/min ({DEMOS_PER_MIN.source})"
    return Estimate(list(cells), secs, src, 60.0 * n / DEMOS_PER_MIN.seconds, note, unknown)
