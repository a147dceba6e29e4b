"""Type aliases for pgjax's annotations; nothing here runs or checks anything."""

from __future__ import annotations

from typing import Any

__all__ = ["PyTree"]

PyTree = Any
"""A pytree of arrays (a parameter tree, an optimizer state, a batch of transitions): any
nesting of tuples, lists, dicts, dataclasses and arrays that ``jax.tree_util`` walks."""
