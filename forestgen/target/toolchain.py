"""Find the arm-none-eabi cross toolchain (gcc, size, nm) and run it."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Sequence

from ..core.errors import ToolchainError

INSTALL_HINT = "apt-get install --no-install-recommends gcc-arm-none-eabi"



@dataclass(frozen=True)
class Toolchain:
    """Paths of the cross tools."""

    gcc: str
    size: str
    nm: str

    def run(self, args: Sequence[str], cwd: Path | None = None) -> str:
        """Run one tool command; a non-zero exit raises ToolchainError with the tool's output."""
        proc = subprocess.run(list(args), cwd=cwd, capture_output=True, text=True)
        if proc.returncode != 0:
            out = (proc.stderr or proc.stdout).strip()
            raise ToolchainError(f"{Path(args[0]).name} failed (exit {proc.returncode}): {out}")
        return proc.stdout

    def version(self) -> str:
        """First line of ``arm-none-eabi-gcc --version``."""
        return self.run([self.gcc, "--version"]).splitlines()[0].strip()


@lru_cache(maxsize=4)
def find_toolchain(prefix: str = "arm-none-eabi-") -> Toolchain:
    """Locate ``<prefix>gcc``, ``<prefix>size`` and ``<prefix>nm`` on PATH, or raise ToolchainError."""
    paths = {tool: shutil.which(prefix + tool) for tool in ("gcc", "size", "nm")}
    missing = [prefix + t for t, p in paths.items() if p is None]
    if missing:
        raise ToolchainError(f"{', '.join(missing)} not found on PATH; install it with: {INSTALL_HINT}")
    return Toolchain(gcc=paths["gcc"], size=paths["size"], nm=paths["nm"])  # type: ignore[arg-type]
