"""How winding is the way through the code? Rooms and returns of one command (issue 28).

Follows one value through a `bench` command as it runs: every call inside the project's
packages (bench, sweeps, reports, methods) that receives it — the table's number, or an object
made from it (its TableSpec, GridSettings, Cells, a cell's RunSpec) — and counts the *rooms*
(modules) those calls are in and the *returns*: each time the followed calls step into a module
they had already left for another one (A → B → A counts one; a loop over 60 cells that calls
into another module counts 60), and the distinct ways between rooms (A → B, once however
often a loop takes it). Calls that never see the value
(validation of one config field, a task lookup) are not on the way and do not count.

    python scripts/call_rooms.py reproduce --table 1 --profile cpu --seeds 3 \
        --tasks PickCube,StackCube --dry-run --workdir /tmp/empty

prints the rooms in order of first visit, the returns per room and the totals, twice: over
every call, and over calls that do work (a property read or a dataclass's __hash__ is reading a
field, not a way between rooms). The command runs
for real (use --dry-run or a smoke profile).
"""

from __future__ import annotations

import sys
from collections import Counter

PACKAGES = ("bench", "sweeps", "reports", "methods")


def main(argv: list[str]) -> None:
    from bench.cli import main as bench_main

    ways = {"calls": _Way(), "work": _Way()}  # every call; calls that are not accessors

    def module_of(frame) -> str:
        name = frame.f_globals.get("__name__", "")
        return name if name.split(".", 1)[0] in PACKAGES else ""

    followed = _followed_types()
    table = int(argv[argv.index("--table") + 1]) if "--table" in argv else None

    def carries(frame) -> bool:
        code = frame.f_code
        n = code.co_argcount + code.co_kwonlyargcount
        for name in code.co_varnames[:n]:
            v = frame.f_locals.get(name)
            if isinstance(v, followed) or (name == "table" and v == table):
                return True
            if isinstance(v, (list, tuple)) and v and isinstance(v[0], followed):
                return True
        return False

    def prof(frame, event, arg):
        if event != "call":
            return
        mod = module_of(frame)
        if mod and carries(frame):
            ways["calls"].enter(mod)
            if not _accessor(frame):
                ways["work"].enter(mod)

    sys.setprofile(prof)
    try:
        bench_main(argv)
    except SystemExit:
        pass
    finally:
        sys.setprofile(None)
    for what, way in ways.items():
        label = {
            "calls": "every call",
            "work": "without accessors (properties, dunders: reading a field moves nowhere)",
        }
        way.print(label[what])


class _Way:
    """Rooms in order of first visit, returns per room, distinct ways, of one kind of call."""

    def __init__(self) -> None:
        self.rooms: list[str] = []
        self.returns: Counter[str] = Counter()
        self.left: set[str] = set()
        self.current = ""
        self.edges: set[tuple[str, str]] = set()

    def enter(self, mod: str) -> None:
        if mod == self.current:
            return
        if mod not in self.rooms:
            self.rooms.append(mod)
        elif mod in self.left:
            self.returns[mod] += 1
        if self.current:
            self.left.add(self.current)
            self.edges.add((self.current, mod))
        self.left.discard(mod)
        self.current = mod

    def print(self, label: str) -> None:
        print(
            f"\n{label}: {len(self.rooms)} rooms, {sum(self.returns.values())} returns to a room "
            f"already left, {len(self.edges)} distinct ways between rooms (a loop over cells "
            "repeats one way)"
        )
        for r in self.rooms:
            print(f"  {r:<28} {self.returns[r]:>4} returns")


def _accessor(frame) -> bool:
    """A dunder (a dataclass's __hash__/__eq__) or a property getter of its first argument."""
    name = frame.f_code.co_name
    if name.startswith("__") and name.endswith("__"):
        return True
    code = frame.f_code
    first = frame.f_locals.get(code.co_varnames[0]) if code.co_argcount else None
    return isinstance(getattr(type(first), name, None), property)


def _followed_types() -> tuple[type, ...]:
    """The objects a table's number becomes on its way (those that exist in this tree)."""
    import importlib

    out = []
    for mod, name in (
        ("bench.reproduce", "TableSpec"),
        ("bench.reproduce", "Cell"),
        ("sweeps.grid", "GridSettings"),
        ("bench.spec", "RunSpec"),
    ):
        try:
            out.append(getattr(importlib.import_module(mod), name))
        except (ImportError, AttributeError):
            pass
    return tuple(out)


if __name__ == "__main__":
    main(sys.argv[1:])
