"""Wheel build hook: the pinned Monocypher 4.0.3 sources into ``forestgen/_vendor/monocypher`` before
the wheel is made (forestgen/core/vendor.py: $FORESTGEN_MONOCYPHER_DIR offline, else the user cache,
else PyPI, hash-checked), so a wheel built from a fresh clone can export and verify update blobs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


class MonocypherHook(BuildHookInterface):
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:
        if self.target_name != "wheel":
            return
        path = Path(self.root) / "forestgen" / "core" / "vendor.py"
        spec = importlib.util.spec_from_file_location("_forestgen_vendor", path)
        assert spec is not None and spec.loader is not None
        vendor = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(vendor)  # standard library only: no forestgen import in the build env
        try:
            vendor.fetch(Path(self.root) / "forestgen" / "_vendor" / "monocypher")
        except vendor.VendorError as exc:
            raise RuntimeError(f"forestgen wheel: {exc}") from None
