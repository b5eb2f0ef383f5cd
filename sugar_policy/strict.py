"""Strict construction of the policy side's dataclass configs from plain dicts (JSON)."""

from __future__ import annotations

from dataclasses import fields


def reject_unknown_keys(cls: type, values: dict, what: str) -> None:
    """Raise ``ValueError`` naming every key of ``values`` that is not a field of the dataclass ``cls``."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {what} key(s) {unknown}; known: {sorted(known)}")
