"""Test helpers for figures: what was drawn (captured before saving) and that the PNG is not blank."""

from pathlib import Path

import numpy as np


def record_figures(monkeypatch, module) -> list[dict]:
    """Spy on ``module.save_figure``: per saved figure its path, axes titles and line data."""
    seen: list[dict] = []
    real = module.save_figure

    def spy(fig, path):
        seen.append({"path": Path(path), "titles": [ax.get_title() for ax in fig.axes],
                     "lines": [[(np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
                                for ln in ax.get_lines()] for ax in fig.axes],
                     "collections": [len(ax.collections) for ax in fig.axes]})
        return real(fig, path)

    monkeypatch.setattr(module, "save_figure", spy)
    return seen


def assert_png_drawn(path: Path, min_ink: float = 0.02) -> np.ndarray:
    """Decode the PNG: a real image of plausible size with at least ``min_ink`` non-white pixels."""
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 500, img.shape
    ink = float((img[..., :3].mean(axis=2) < 0.85).mean())
    assert ink >= min_ink, f"{path}: only {ink:.1%} of the pixels are drawn"
    return img
