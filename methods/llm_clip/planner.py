"""The planner step of LLM+CLIP: sub-goal texts per task.

The paper asks an LLM to list a task's sub-goals; its public code has no LLM call and uses fixed
prompts. `PinnedPlanner` returns those prompts (`Task.llm_subgoals`, reports/reference/paper.md §4). An LLM
client implements `Planner` and is added to `PLANNERS`.
"""

from __future__ import annotations

from typing import Protocol

from bench.errors import BenchError
from bench.tasks import Task


class Planner(Protocol):
    name: str  # shown in tags and reports
    stub: bool  # True when no real planning happens

    def subgoals(self, task: Task) -> tuple[str, ...]:
        """The task's sub-goal texts, in execution order (at least one)."""


class PinnedPlanner:
    """The paper's fixed prompts per task (no LLM call, as in the public code)."""

    name = "pinned"
    stub = False  # faithful to the public code, which used fixed prompts too

    def subgoals(self, task: Task) -> tuple[str, ...]:
        if not task.llm_subgoals:
            raise BenchError(
                f"llm_clip: task {task.name} has no pinned sub-goals (Task.llm_subgoals)"
            )
        return tuple(task.llm_subgoals)


PLANNERS: dict[str, type] = {"pinned": PinnedPlanner}


def make_planner(name: str) -> Planner:
    if name not in PLANNERS:
        raise BenchError(f"llm_clip: unknown planner {name!r}; valid: {', '.join(PLANNERS)}")
    return PLANNERS[name]()
