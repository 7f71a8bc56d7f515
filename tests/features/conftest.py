"""Fixtures shared by the feature tests."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """One intra-op thread: on a shared, oversubscribed CPU, OpenMP's spinning makes
    2-thread convolutions up to ~40x slower (measured on EfficientNet, 4 x 32x48)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
