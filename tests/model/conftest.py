"""Fixtures for the model tests."""

from __future__ import annotations

import pytest
from model_cells import make_cell

from bms_node.model.params import CellParams


@pytest.fixture
def cell() -> CellParams:
    return make_cell()
