"""Checks by identity: a learner passes the same arrays every iteration, and telling that they
are the very ones already checked or converted costs less than checking or converting them
again. The caller holds the objects it compares against, so no other can take their place."""

from __future__ import annotations

import operator
from collections.abc import Sequence


def same_objects(a: Sequence[object], b: Sequence[object]) -> bool:
    """Whether `a` and `b` hold the same objects (not equal ones), in the same order."""
    return len(a) == len(b) and all(map(operator.is_, a, b))
