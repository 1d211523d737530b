from __future__ import annotations

import pytest

from tests.bus import Bus


@pytest.fixture
def bus(tmp_path):
    b = Bus(tmp_path)
    yield b
    b.close()
