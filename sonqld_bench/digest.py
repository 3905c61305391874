"""One SHA-1 over arrays' bytes: the benchmarks' check that two runs are the same bit for bit."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

import numpy as np


def sha1(arrays: Iterable[np.ndarray]) -> str:
    """The arrays' bytes in order, each C-contiguous (shapes and dtypes are not hashed)."""
    digest = hashlib.sha1()
    for a in arrays:
        digest.update(np.ascontiguousarray(a).tobytes())
    return digest.hexdigest()
