"""Search spaces as data: what a sweep may tune in a labeller's or a policy's config.

A labeller (bench.labelling.Labeller) and a policy (bench.policies.registry.PolicyKind) both
declare `search_space = {field: Param}`, one entry per tuned config field (a labeller's Config
field, a policy's Train field), in the order a trial draws them; the registries check that
every key names a field, and sweeps/spaces.py draws every space with one function. Plain
data, no optuna: declaring a space costs nothing where no sweep runs.

    search_space = {
        "lr": log_range(1e-4, 2e-3, "CoTPC: 5e-4"),          # log-uniform float
        "num_slots": int_range(2, 16, "InfoCon's runs: 10"),  # uniform int
        "features": choice("full", "ee"),                     # one of the choices
        "pretrain_iters": scale_range(0.25, 4.0, key="pretrain_scale"),  # x the profile's value
    }
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal


@dataclass(frozen=True)
class Param:
    """How a sweep draws one config field.

    kind "float"/"int": uniform in [low, high], log-uniform when `log`; "choice": one of
    `choices`. `note` says where the range comes from (the paper's value it is centred on).
    `key` names the trial parameter when it is not the field's own name. `scales`: the draw is
    a factor on the profile's own value of the field (a positive count, e.g. InfoCon's
    pretraining length), so one space serves every profile: field = max(1, round(value x draw)).
    """

    kind: Literal["float", "int", "choice"]
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    choices: tuple[Any, ...] = ()
    note: str = ""
    key: str = ""
    scales: bool = False

    def __post_init__(self) -> None:
        if self.kind == "choice" and not self.choices:
            raise ValueError("a choice parameter needs choices")
        if self.kind != "choice" and not self.low < self.high:
            raise ValueError(f"range [{self.low}, {self.high}] is empty")
        if self.log and self.low <= 0:
            raise ValueError("a log range must be positive")
        if self.scales and self.kind != "float":
            raise ValueError("a scale factor is a float range")

    def scaled(self, value: int, factor: float) -> int:
        """The field's value for a drawn `factor` of the profile's `value` (`scales`)."""
        return max(1, round(value * factor))


def log_range(low: float, high: float, note: str = "") -> Param:
    return Param("float", low, high, log=True, note=note)


def uniform_range(low: float, high: float, note: str = "") -> Param:
    return Param("float", low, high, note=note)


def int_range(low: int, high: int, note: str = "", *, log: bool = False) -> Param:
    return Param("int", low, high, log=log, note=note)


def choice(*choices: Any, note: str = "") -> Param:
    return Param("choice", choices=choices, note=note)


def scale_range(low: float, high: float, note: str = "", *, key: str) -> Param:
    """A log-uniform factor on the profile's value of the field, drawn as trial parameter `key`."""
    return Param("float", low, high, log=True, note=note, key=key, scales=True)
