from __future__ import annotations

import pytest
import torch

from tests.bus import Bus


@pytest.fixture
def bus(tmp_path):
    b = Bus(tmp_path)
    yield b
    b.close()


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models on a shared 2-core machine run fastest on one thread; restored after the module.
    Opt in per module with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
