"""The EFOLD paper's printed numbers, read from ``../shared/paper/efold-tables.json`` (:data:`PAPER_TABLES_JSON`).

Every "paper" row or cell of a generated table comes from here, never typed into the code. The file is not part
of a clean clone: :func:`load_paper_tables` then returns empty tables whose ``missing`` says why, and the tables
are written without paper rows and say so. A file that is there but not in the expected layout raises
``ValueError``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from efold_lib.paths import PAPER_TABLES_JSON, REPO_DIR

__all__ = ["PAPER_TABLES_JSON", "PaperTables", "load_paper_tables"]


@dataclass
class PaperTables:
    """The paper's Tables II, III and IV as printed (from :func:`load_paper_tables`), or why they are missing."""

    table2: dict[str, dict[tuple[float, float], dict[str, float]]] = field(default_factory=dict)
    """Per policy (``dense``, ``sparse``) and (alpha rad, omega rad/step): ``{"mse", "latency_steps",
    "saturation_pct", "energy_per_100_steps"}`` (the paper's MSE, L in steps, saturation in %, mean energy)."""
    table3: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per policy: ``{"tp_steps", "tst_steps", "overshoot_pct", "ess_pct"}`` (steps, steps, %, %)."""
    table4: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per ``"<policy>+<sensor>"`` (``dense+camera``, ...; ``direct`` for direct control): the human-online cells
    that the paper prints, of ``{"mse" (rad, as printed), "saturation_pct", "drop_pct", "hits", "failures"}``."""
    training_final: dict[str, float] = field(default_factory=dict)
    """Per reward (``dense``, ``sparse``): the validation success the paper reaches after 200 epochs (Fig. 5)."""
    source: str | None = None
    """The file the numbers came from (relative to the repository root when it is next to it, as
    ``../shared/paper/efold-tables.json``); ``None`` when there are none."""
    missing: str | None = None
    """Why there are no paper numbers (``None`` when there are)."""

    @property
    def pong(self) -> dict[str, dict[str, int]]:
        """Table IV's Pong part: ``{"direct" | "<policy>+<sensor>": {"hits", "failures"}}`` (5 games of 5 balls)."""
        out: dict[str, dict[str, int]] = {}
        for key, cell in self.table4.items():
            if "hits" in cell and "failures" in cell:
                name = "direct" if key.startswith("direct+") else key
                out.setdefault(name, {"hits": int(cell["hits"]), "failures": int(cell["failures"])})
        return out


_TABLE_II_FIELDS = {
    "mse": "mse",
    "latency_steps": "latency_steps",
    "saturation_pct": "sat_pct",
    "energy_per_100_steps": "energy",
}
_TABLE_III_FIELDS = {"tp_steps": "tp_steps", "tst_steps": "tst_steps", "overshoot_pct": "os_pct", "ess_pct": "ess_pct"}
_TABLE_IV_FIELDS = {
    "mse": "mse",
    "saturation_pct": "sat_pct",
    "drop_pct": "drop_pct",
    "hits": "hit",
    "failures": "failure",
}


def load_paper_tables(path: str | os.PathLike[str] = PAPER_TABLES_JSON) -> PaperTables:
    """The paper's Tables II, III and IV from ``path`` (the layout of ``../shared/paper/efold-tables.json``).

    An absent file gives empty tables whose ``missing`` says so; a file that is there but unreadable or not in
    that layout raises ``ValueError`` naming it.
    """
    p = Path(path)
    if not p.is_file():
        return PaperTables(missing=f"the paper's numbers ({p.name}, expected at {p}) are not in this checkout")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
        t2: dict[str, dict[tuple[float, float], dict[str, float]]] = {}
        for row in data["table_II_sinusoid_200_tests"]:
            cell = (float(row["alpha"]), float(row["omega"]))
            t2.setdefault(str(row["policy"]).lower(), {})[cell] = {
                ours: float(row[theirs]) for ours, theirs in _TABLE_II_FIELDS.items()
            }
        t3 = {
            str(row["policy"]).lower(): {ours: float(row[theirs]) for ours, theirs in _TABLE_III_FIELDS.items()}
            for row in data["table_III_step_200_tests"]
        }
        t4 = {
            f"{str(row['policy']).lower()}+{str(row['sensor']).lower()}": {
                ours: float(row[theirs]) for ours, theirs in _TABLE_IV_FIELDS.items() if theirs in row
            }
            for row in data.get("table_IV_human_online_5_tests", [])
        }
        final = {str(k).lower(): float(v) for k, v in data.get("training_success_final", {}).items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{p}: not the paper's tables ({type(exc).__name__}: {exc})") from None
    return PaperTables(table2=t2, table3=t3, table4=t4, training_final=final, source=_shown(p))


def _shown(path: Path) -> str:
    """``path`` as the tables name it: relative to the repository root when it lies beside it, else as given."""
    p = path.resolve()
    return os.path.relpath(p, REPO_DIR) if p.is_relative_to(REPO_DIR.parent) else str(path)
