"""Fixtures of the index tests (helpers live in ``tests/index/helpers.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.index.helpers import HistogramEncoder, write_submap_map


@pytest.fixture
def encoder() -> HistogramEncoder:
    return HistogramEncoder()


@pytest.fixture
def small_map(tmp_path) -> tuple[Path, dict]:
    root = tmp_path / "map"
    return root, write_submap_map(root)
