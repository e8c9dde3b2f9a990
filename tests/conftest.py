from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def bundled_table_path() -> Path:
    return ROOT / "data" / "fibroblasts_fibrin_3d.csv"
