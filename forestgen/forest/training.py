"""Training the base inter-individual forest on a data set, and the metadata its model file carries
(what ``forestgen train`` does; the main job and the studies call it without the command line)."""

from __future__ import annotations

import dataclasses
from typing import Any

from ..data.features import FEATURE_SETS, FEATURE_UNITS, Dataset
from .hybrid import HybridForestRegressor
from .modelio import feature_pipeline
from .policies import Rule


def train_base(data: Dataset, n_estimators: int = 100, max_depth: int = 6, update_n_estimators: int = 100,
               update_max_depth: int = 10, policy: Rule | None = None, n_jobs: int = 2,
               random_state: int = 0) -> HybridForestRegressor:
    """The base forest (the study's 100 trees of depth 6 unless told otherwise) fitted on ``data``,
    with the update shape and policy its model file stores."""
    return HybridForestRegressor(n_estimators=n_estimators, max_depth=max_depth,
                                 update_n_estimators=update_n_estimators, update_max_depth=update_max_depth,
                                 policy=policy, n_jobs=n_jobs, random_state=random_state).fit(data.X, data.y)


def base_metadata(data: Dataset, command: str, grid: dict[str, Any] | None = None,
                  source: str = "schreiber2019") -> dict[str, Any]:
    """The model file's metadata of a base trained on ``data`` (from ``source``: the bundled data's name or
    a table's path): feature names and units, the feature pipeline the device must reproduce, and the
    provenance (data, subjects, rows, the command)."""
    config = data.config
    names = list(FEATURE_SETS[config.feature_set])
    provenance: dict[str, Any] = {"data": source, "subjects": data.subjects, "n_cycles": data.n_cycles,
                                  "n_rows": int(data.y.shape[0]), "feature_config": dataclasses.asdict(config),
                                  "command": command}
    if grid:
        provenance["grid_search"] = grid
    return {"feature_names": names, "feature_units": [FEATURE_UNITS[n] for n in names],
            "feature_pipeline": feature_pipeline(config, data.cycles), "provenance": provenance}


__all__ = ["train_base", "base_metadata"]
