"""forestgen: adaptive ankle-torque random forests, exported to bit-exact fixed-point C.

Public names are imported lazily (PEP 562) so that ``import forestgen`` stays fast and a
command only pays for the modules it uses.
"""

from __future__ import annotations

import importlib
from typing import Any

from .core.version import __version__

_LAZY = {
    # data and features
    "load_cycles": "forestgen.data.gait",
    "GaitCycle": "forestgen.data.gait",
    "make_synthetic_cycles": "forestgen.data.synthetic",
    "FeatureConfig": "forestgen.data.features",
    "FEATURE_SETS": "forestgen.data.features",
    "build_dataset": "forestgen.data.features",
    "normative_torque": "forestgen.data.normative",
    "load_trial_timeseries": "forestgen.data.gait",
    "Dataset": "forestgen.data.features",
    # models
    "HybridForestRegressor": "forestgen.forest.hybrid",
    "Segment": "forestgen.forest.hybrid",
    "TreeArrays": "forestgen.forest.trees",
    "save_model": "forestgen.forest.modelio",
    "load_model": "forestgen.forest.modelio",
    "read_header": "forestgen.forest.modelio",
    "UpdateReport": "forestgen.forest.hybrid",
    "fit_forest": "forestgen.forest.fastfit",
    "fit_segment_q": "forestgen.fixed.fit_q",
    "policy_from_spec": "forestgen.forest.policies",
    "grid_search_base": "forestgen.forest.gridsearch",
    # fixed point and C
    "to_ir": "forestgen.fixed.ir",
    "quantize": "forestgen.fixed.fixedpoint",
    "export": "forestgen.codegen.export",
    "verify": "forestgen.codegen.harness",
    "ForestIR": "forestgen.fixed.ir",
    "FixedPointForest": "forestgen.fixed.fixedpoint",
    "build_harness": "forestgen.codegen.harness",
    # runtime update blobs
    "BaseAbi": "forestgen.update.blob",
    "write_segment_blob": "forestgen.update.blob",
    "validate_blob": "forestgen.update.blob",
    "export_blobs": "forestgen.update.blob",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'forestgen' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
