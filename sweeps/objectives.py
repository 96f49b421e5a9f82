"""Sweep objectives: what a trial measures, which way is better, and its intermediate values.

| objective       | direction | runs                               | final value            | pruned on              |
| --------------- | --------- | ---------------------------------- | ---------------------- | ---------------------- |
| his             | minimize  | pipeline.run_label (no policy)     | HIS on the train demos | `<labeller>/his` at fit checkpoints (InfoCon) |
| f1_5, precision_5, recall_5 (and _2, _10) | maximize | pipeline.run_label | `keys/<name>` on the train demos | not pruned |
| mirror, two_sided | minimize | pipeline.run_label               | `keys/<name>` on the train demos | not pruned |
| success_val     | maximize  | pipeline.run (labels, the policy, eval on `val` seeds only) | success_once/val | `eval/success_once/val` |

Success is tuned on the task's `val` seeds (bench.tasks.Task.seed_range("val"), disjoint from
the demos' and from the unseen seeds that reports show), never on a split a report shows as a
result. HIS needs ground-truth key states, which only demonstrations have, so the `his`
objective scores the training demos themselves: a labeller tuned on HIS is tuned on the set it
labels (as the paper's HIS table is). So do the key-state objectives (bench.metrics
`key_metric_directions`, one objective each): unlike HIS, which more key states can only lower,
precision, F1, the mirror and the two-sided mean charge key states that match nothing, so a
sweep over K (`num_slots`) on them has an optimum inside its range.

Intermediate values reach a trial two ways, both by name: the pipeline's `report(name, value,
step)` callback and the metrics the stages log to the trial's tracker run (a labeller's
checkpoint HIS). `is_intermediate(name)` picks the ones that measure the objective itself; a
value of another quantity (HIS during a success sweep) is never used for pruning.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.errors import BenchError
from bench.metrics import key_metric_directions

if TYPE_CHECKING:
    from bench.spec import RunSpec
    from sweeps.study import SweepSettings


@dataclass(frozen=True)
class Objective:
    name: str
    direction: str  # "minimize" | "maximize" (optuna's spelling)
    metric: str  # tracker metric name of the final value
    full_pipeline: bool  # True: labels + policy + evaluation (and the policy's space is tuned)
    description: str
    eval_splits: tuple[str, ...] = ()  # the only splits a trial evaluates (full pipeline)

    def is_intermediate(self, name: str) -> bool:
        """Is a reported/logged value named `name` an intermediate value of this objective?"""
        if self.name == "his":
            return name.endswith("/his") and not name.startswith("his")  # e.g. infocon/his
        if not self.full_pipeline:  # key-state metrics: no labeller logs them while fitting
            return False
        return name == f"eval/{self.metric}"

    def run(
        self,
        settings: SweepSettings,
        overrides: Mapping[str, Any],
        train_overrides: Mapping[str, Any],
        *,
        seed: int,
        report: Callable[[str, float, int], None] | None = None,
        **common: Any,
    ) -> tuple[Any, float]:
        """One configuration through the objective's pipeline -> (outcome, value): `run_label`
        for `his`, `run` for success (the policy, evaluated on `eval_splits` only). `common`:
        the pipeline's workdir, tracker, parent_run_id, progress and kind."""
        from bench import pipeline

        spec = self.spec(settings, overrides, train_overrides, seed)
        if self.full_pipeline:
            outcome: Any = pipeline.run(spec, report=report, **common)
        else:
            outcome = pipeline.run_label(spec, **common)
        return outcome, self.value(outcome)

    def spec(
        self,
        settings: SweepSettings,
        overrides: Mapping[str, Any],
        train_overrides: Mapping[str, Any],
        seed: int,
    ) -> RunSpec:
        """A trial's run, resolved (bench.spec): the objective's pipeline (a full run evaluated
        on `eval_splits` only, or a label-only run) with the suggested overrides."""
        from bench.spec import resolve

        full = self.full_pipeline
        return resolve(
            settings.method,
            settings.task,
            settings.profile,
            policy=settings.policy if full else None,
            overrides=dict(overrides),
            train_overrides=dict(train_overrides) if full else None,
            seed=seed,
            demos=Path(settings.demos) if settings.demos else None,
            eval_splits=self.eval_splits if full else None,
            read_demos=False,  # demos_stage reads it
        )

    def value(self, outcome: Any) -> float:
        """The objective's value of a pipeline outcome (BenchError if absent or not finite)."""
        if self.full_pipeline:
            split = self.metric.split("/", 1)[1]
            if split not in outcome.eval.splits:
                raise BenchError(
                    f"objective {self.name}: evaluation has no {split!r} split "
                    f"({', '.join(outcome.eval.splits)})"
                )
            value = float(outcome.eval.splits[split].rate)
        else:
            if self.metric not in outcome.quality:
                raise BenchError(
                    f"objective {self.name}: the labelling run logged no {self.metric}"
                )
            value = float(outcome.quality[self.metric])
        if not math.isfinite(value):
            raise BenchError(f"objective {self.name} is {value} (not finite)")
        return value


OBJECTIVES: dict[str, Objective] = {
    o.name: o
    for o in (
        Objective(
            "his",
            "minimize",
            "his",
            False,
            "label quality only: HIS vs ground truth (lower is better)",
        ),
        *(
            Objective(
                name,
                way,
                f"keys/{name}",
                False,
                f"label quality only: key-state {name} vs ground truth "
                f"({'higher' if way == 'maximize' else 'lower'} is better; bench/metrics.py)",
            )
            for name, way in key_metric_directions().items()
        ),
        Objective(
            "success_val",
            "maximize",
            "success_once/val",
            True,
            "policy success on the task's validation seeds (never the reported unseen seeds)",
            ("val",),
        ),
    )
}


def get_objective(name: str) -> Objective:
    from bench.validate import lookup

    try:
        return lookup(OBJECTIVES, name, "objective")[1]
    except BenchError:
        hint = (
            " (success_unseen/success_seen were removed: tuning on the reported seeds biases them)"
            if name in ("success_unseen", "success_seen")
            else ""
        )
        raise BenchError(
            f"unknown objective {name!r}; valid objectives: {', '.join(OBJECTIVES)}{hint}"
        ) from None


def direction(name: str) -> str:
    return get_objective(name).direction
