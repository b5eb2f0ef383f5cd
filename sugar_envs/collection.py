"""When a closed task env runs its full garbage collection (kept free of the simulator: the policy side imports it).

A task env's ``close`` collects what its scene rebuilds left (``SugarTaskEnv._clear`` skips most collections).
A full collection costs 0.2-0.4 s in a process holding torch, and an evaluation closes an env at every task it
moves past, so ``collection_deferred`` lets a caller close several envs and collect once.
"""

from __future__ import annotations

import contextlib
import gc


class _State:
    depth = 0
    """Nesting depth of ``collection_deferred``."""
    skipped = False
    """Whether a close inside it skipped its collection."""


def collect_after_close() -> None:
    """What a task env's ``close`` runs last: a full collection now, or inside ``collection_deferred`` one on
    leaving it."""
    if _State.depth:
        _State.skipped = True
    else:
        gc.collect()


@contextlib.contextmanager
def collection_deferred():
    """Task envs closed inside skip their full collection; one runs on leaving if any did."""
    _State.depth += 1
    try:
        yield
    finally:
        _State.depth -= 1
        if _State.depth == 0 and _State.skipped:
            _State.skipped = False
            gc.collect()
