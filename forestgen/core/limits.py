"""The device loader's budgets, which the update policies plan against and the loader enforces."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LoaderLimits:
    """Budgets the device loader enforces (``fg_abi_t`` besides the ABI id and feature count)."""

    max_depth: int = 12
    max_nodes: int = 1 << 20
    max_total_trees: int = 4096


__all__ = ["LoaderLimits"]
