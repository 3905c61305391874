"""Shared test settings and fixtures."""

from collections.abc import Iterator
from contextlib import ExitStack

import pytest
import torch

# Two cores, shared: torch's OpenMP threads spinning against other processes made a tiny
# training step 80× slower here. One intra-op thread is what the learner uses by default too.
torch.set_num_threads(1)


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    """Cleanups (children, sessions, subscribers) that run when the test ends, pass or fail."""
    with ExitStack() as s:
        yield s
