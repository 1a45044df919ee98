"""Counts in messages: `counted(1, "episode")` is '1 episode', `counted(2, "episode")`
'2 episodes'; a count that is not a number ('?', from a damaged checkpoint) takes the plural."""

from __future__ import annotations


def counted(n, noun: str, plural: str | None = None) -> str:
    """`n` and `noun`, plural (`plural`, or `noun` + 's') unless `n` is 1."""
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"
