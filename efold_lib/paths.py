"""Where the repository's data lives, resolved from the package location (never the cwd)."""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR: Path = Path(__file__).resolve().parent
REPO_DIR: Path = PACKAGE_DIR.parent
DATA_DIR: Path = REPO_DIR / "data"
POLICIES_DIR: Path = DATA_DIR / "policies"
PEERS_DIR: Path = DATA_DIR / "peers"
TRAINING_DIR: Path = DATA_DIR / "training"
RESULTS_DIR: Path = DATA_DIR / "results"
SHARED_DIR: Path = REPO_DIR.parent / "shared"
"""Read-only project material next to the repository (``../shared``); absent in a clean clone."""
PAPER_TABLES_JSON: Path = SHARED_DIR / "paper" / "efold-tables.json"
"""The numbers printed in the EFOLD paper's Tables II-IV, with units: the source of the tables' paper rows."""
