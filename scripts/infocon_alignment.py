"""Does each difference from the public InfoCon code matter? One fit per public-code option.

Issue 25 item 2. On one task's demo set (the profile's, or `--demos FILE`) and one seed, fits
InfoCon at our defaults, at each single option of methods/infocon/config.py `PUBLIC_CODE` (the
public code's form of one choice, everything else ours), and at the `infocon_public` preset
(all of them at once), and prints one row each: HIS under both ground-truth conventions,
activated concepts per trajectory, and the fit + label seconds.

    python scripts/infocon_alignment.py --task PickCube --profile cpu --seed 0 \
        --workdir .bench --out alignment-PickCube.json

Labels go through the pipeline's cache (`<workdir>/labels/<task>/`): a row already fitted (by
this script or `bench label` with the same config, seed and demos) is read back and shows
"cached" instead of seconds — use a fresh `--workdir` (with `--demos` pointing at the set) to
time every fit. Variants that agree on PRETRAIN_FIELDS (gen_norm, dis_form) share the default's
pretraining checkpoint, so their seconds are the main phase's only. No MLflow run is made.
`--only default,mlp` fits a subset (names: default, the PUBLIC_CODE keys, all_public).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from bench.errors import BenchError
from bench.io import atomic_write_text
from bench.labelling import config_to_dict, get_spec
from bench.pipeline import demos_stage, his_stage, label_stage
from bench.spec import RunSpec, resolve
from bench.tasks import GT_CONVENTIONS
from methods.infocon.config import PUBLIC_CODE

ALL_PUBLIC = "all_public"


def variants() -> dict[str, tuple[str, dict[str, Any]]]:
    """Row name -> (method, `--set` overrides): ours, each public-code option alone, all."""
    rows: dict[str, tuple[str, dict[str, Any]]] = {"default": ("infocon", {})}
    rows |= {name: ("infocon", dict(o)) for name, o in PUBLIC_CODE.items()}
    rows[ALL_PUBLIC] = ("infocon_public", {})
    return rows


def pick(only: str | None, names: list[str] | None = None) -> list[str]:
    """The `--only` names (comma-separated, in the order given) among `names` (default: the
    variants), or all of them; BenchError naming the unknown ones and the valid choices."""
    names = names or list(variants())
    if not only:
        return names
    chosen = [n.strip() for n in only.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in names]
    if unknown:
        raise BenchError(f"--only: unknown {', '.join(unknown)}; valid: {', '.join(names)}")
    return chosen


def measure(spec: RunSpec, trajs: list, workdir: Path, progress: bool) -> dict[str, Any]:
    """Fit + label one variant (cached); its HIS under each convention, concepts and seconds."""
    labels = label_stage(spec, trajs, workdir, progress=progress)
    row: dict[str, Any] = {
        f"his/{c}": his_stage(labels, trajs, spec.task, c).mean for c in GT_CONVENTIONS
    }
    return row | {
        "activated": labels.diagnostics.get("concepts/activated", float("nan")),
        "seconds": float("nan") if labels.cached else labels.seconds,  # the cache has none
        "cached": labels.cached,
        "label_key": labels.cache_key,
    }


def table(rows: dict[str, dict[str, Any]], overrides: dict[str, dict[str, Any]]) -> str:
    head = ["variant", "overrides", *(f"HIS ({c})" for c in GT_CONVENTIONS), "concepts", "fit s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        sets = ", ".join(f"{k}={v}" for k, v in overrides[name].items()) or "—"
        secs = "cached" if r["cached"] else f"{r['seconds']:.0f}"
        his = [f"{r[f'his/{c}']:.2f}" for c in GT_CONVENTIONS]
        lines.append(
            f"| {name} | {sets} | " + " | ".join(his) + f" | {r['activated']:.2f} | {secs} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default=".bench")
    ap.add_argument("--demos", default=None, help="a demo .h5 file instead of the profile's set")
    ap.add_argument("--only", default=None, help="comma-separated variant names")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    try:
        names = pick(args.only)
        workdir = Path(args.workdir)
        demos = Path(args.demos) if args.demos else None
        rows_def = variants()
        specs = {
            n: resolve(
                rows_def[n][0],
                args.task,
                args.profile,
                overrides=rows_def[n][1],
                seed=args.seed,
                demos=demos,
            )
            for n in names
        }
    except BenchError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    first = specs[names[0]]
    trajs = demos_stage(first.demos, workdir, progress=not args.quiet).trajs  # one set for all
    rows = {n: measure(specs[n], trajs, workdir, not args.quiet) for n in names}
    base = config_to_dict(get_spec("infocon").make_config(args.profile), every_field=True)
    shown = {
        n: {
            k: v
            for k, v in config_to_dict(specs[n].labeller_config, every_field=True).items()
            if base[k] != v
        }
        for n in names
    }
    for o in shown.values():
        o.pop("seed", None)
    print(
        f"\nInfoCon vs the public code's choices: {args.task}, profile {args.profile}, "
        f"seed {args.seed}, {len(trajs)} demos\n"
    )
    print(table(rows, shown))
    if args.out:
        doc = {
            "task": args.task,
            "profile": args.profile,
            "seed": args.seed,
            "num_demos": len(trajs),
            "rows": {n: rows[n] | {"overrides": shown[n]} for n in names},
        }
        atomic_write_text(Path(args.out), json.dumps(doc, indent=1, default=str))


if __name__ == "__main__":
    main()
