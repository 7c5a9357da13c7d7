"""forestgen: adaptive ankle-torque random forests, exported to bit-exact fixed-point C.

Public names are imported lazily (PEP 562) so that ``import forestgen`` stays fast and a
command only pays for the modules it uses.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    # data and features
    "load_cycles": "forestgen.data",
    "GaitCycle": "forestgen.data",
    "make_synthetic_cycles": "forestgen.synthetic",
    "FeatureConfig": "forestgen.features",
    "FEATURE_SETS": "forestgen.features",
    "build_dataset": "forestgen.features",
    "normative_torque": "forestgen.normative",
    "load_trial_timeseries": "forestgen.data",
    "Dataset": "forestgen.features",
    # models
    "HybridForestRegressor": "forestgen.hybrid",
    "Segment": "forestgen.hybrid",
    "TreeArrays": "forestgen.trees",
    "save_model": "forestgen.modelio",
    "load_model": "forestgen.modelio",
    "read_header": "forestgen.modelio",
    "UpdateReport": "forestgen.hybrid",
    "fit_forest": "forestgen.fastfit",
    "fit_segment_q": "forestgen.fit_q",
    "policy_from_spec": "forestgen.policies",
    "grid_search_base": "forestgen.gridsearch",
    # fixed point and C
    "to_ir": "forestgen.ir",
    "quantize": "forestgen.fixedpoint",
    "export": "forestgen.codegen",
    "verify": "forestgen.harness",
    "ForestIR": "forestgen.ir",
    "FixedPointForest": "forestgen.fixedpoint",
    "build_harness": "forestgen.harness",
    # runtime update blobs
    "BaseAbi": "forestgen.blob",
    "write_segment_blob": "forestgen.blob",
    "validate_blob": "forestgen.blob",
    "export_blobs": "forestgen.blob",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'forestgen' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
