"""The one R² of forestgen (every module and report uses it)."""

from __future__ import annotations

from typing import Any

import numpy as np


def r2_score(y: Any, pred: Any) -> float:
    """Coefficient of determination ``1 - SS_res / SS_tot`` over all rows (scikit-learn's ``r2_score``).

    A constant target (all values equal) has no variance to explain: 1.0 if it is predicted exactly, else
    0.0 (scikit-learn's ``force_finite`` rule, so a threshold policy sees a finite number; unlike
    scikit-learn the test is exact equality, not a float mean that may leave a 1e-33 ``SS_tot``); no rows: nan."""
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    pred = np.asarray(pred, dtype=np.float64).reshape(-1)
    if y.shape != pred.shape:
        raise ValueError(f"r2_score: {y.size} targets but {pred.size} predictions")
    if y.size == 0:
        return float("nan")
    ss_res = float(np.sum((y - pred) ** 2))
    if np.all(y == y[0]):
        return 1.0 if ss_res == 0.0 else 0.0
    return 1.0 - ss_res / float(np.sum((y - y.mean()) ** 2))
