from __future__ import annotations

import os
from pathlib import Path

import pytest

# the project's ../shared/data; PRAM_SHARED_DATA names it where the checkout is elsewhere (a git worktree)
SHARED_DATA = Path(os.environ.get("PRAM_SHARED_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", default=False, help="also run long real-data tests")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-slow"):
        return
    skip = pytest.mark.skip(reason="long real-data test: run with --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def shared_dataset(name: str) -> Path:
    p = SHARED_DATA / name
    if not (p / "mapping.txt").is_file():
        pytest.skip(f"real data not available: {p} (the project's ../shared/data)")
    return p


@pytest.fixture
def shared_data():
    return shared_dataset
