"""The checks every config dataclass validates with, so that a bad value always fails the same
way: a ``ValueError`` naming the key, the value given and what is allowed."""

from __future__ import annotations


def check(ok: bool, message: str) -> None:
    """Raises ``ValueError(message)`` unless ``ok``."""
    if not ok:
        raise ValueError(message)


def check_choice(name: str, value, allowed) -> None:
    """``value`` must be one of ``allowed``."""
    check(value in allowed, f"{name}={value!r} is not allowed; choose one of {sorted(allowed)}")


def check_at_least(name: str, value, minimum) -> None:
    """``value`` must be at least ``minimum``."""
    check(value >= minimum, f"{name}={value} is not allowed; it must be >= {minimum}")
