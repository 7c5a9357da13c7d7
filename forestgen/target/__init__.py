"""Cortex-M4 target measurement: cross-compile (``toolchain``, ``image``), size, emulate and count
instructions (``emulator``), estimate cycles (``cycles``). See docs/target.md."""

from __future__ import annotations

from .cycles import CycleEstimate, CycleModel, estimate_cycles
from .emulator import CallStats, Emulator
from .image import Image, MemoryConfig, build_image, build_model_image
from .toolchain import Toolchain, find_toolchain

__all__ = [
    "Toolchain", "find_toolchain",
    "Image", "MemoryConfig", "build_image", "build_model_image",
    "CallStats", "Emulator",
    "CycleEstimate", "CycleModel", "estimate_cycles",
]
