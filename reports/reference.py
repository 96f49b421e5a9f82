"""The InfoCon paper's own numbers (reports/reference/*.csv, copied from the shared reference).

Every value read here is shown in reports under `PAPER_LABEL`, never mixed into our statistics.
Names match our tags: methods are labeller registry names (`infocon`, `awe`, ...), tasks are the
paper's task names (`PickCube`, ...), splits are `seen`, `unseen`, `unseen_faucet`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

REFERENCE_DIR = Path(__file__).resolve().parent / "reference"
PAPER_LABEL = "paper (ManiSkill2, GPU budgets)"

# Table 5 column pairs -> the labeller preset they correspond to.
CONCEPT_COLUMNS = {
    "infocon": ("with_reconstruction_mean", "with_reconstruction_spread"),
    "infocon_no_pretrain": ("without_reconstruction_mean", "without_reconstruction_spread"),
}


@dataclass(frozen=True)
class Reference:
    """The paper's tables in long form.

    success: table, method, task, split, value (%); his: table, method, task, value;
    concepts: method, task, value (mean activated concepts), spread.
    """

    success: pd.DataFrame
    his: pd.DataFrame
    concepts: pd.DataFrame

    def task_order(self) -> list[str]:
        """Tasks in the paper's column order."""
        return list(dict.fromkeys(self.success["task"]))

    def success_for(
        self, tables: tuple[str, ...], methods: tuple[str, ...] | None = None
    ) -> pd.DataFrame:
        df = self.success[self.success["table"].isin(tables)]
        if methods is not None:
            df = df[df["method"].isin(methods)]
        return df.drop_duplicates(["method", "task", "split"], keep="first")

    def his_for(self, table: str) -> pd.DataFrame:
        return self.his[self.his["table"] == table]


def _read(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, comment="#")


def load_reference(directory: Path = REFERENCE_DIR) -> Reference:
    """Read the three CSVs; a missing file gives an empty table (reports then show "—")."""
    directory = Path(directory)

    def read(name: str, cols: list[str]) -> pd.DataFrame:
        p = directory / name
        return _read(p) if p.exists() else pd.DataFrame(columns=cols)

    success = read("paper_success_rates.csv", ["table", "method", "task", "split", "success_rate"])
    success = success.rename(columns={"success_rate": "value"})
    his = read("paper_his.csv", ["table", "method", "task", "his"]).rename(columns={"his": "value"})
    raw = read("paper_activated_concepts.csv", ["task"])
    rows = []
    for method, (mean_col, spread_col) in CONCEPT_COLUMNS.items():
        if mean_col in raw:
            for _, r in raw.iterrows():
                rows.append(
                    {
                        "method": method,
                        "task": r["task"],
                        "value": float(r[mean_col]),
                        "spread": float(r[spread_col]),
                    }
                )
    concepts = pd.DataFrame(rows, columns=["method", "task", "value", "spread"])
    return Reference(success=success, his=his, concepts=concepts)
