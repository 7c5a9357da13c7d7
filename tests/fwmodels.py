"""Shared test models of the firmware tests: a small study4 base (subject 2014001 held out) and a
bad update trained on 1.5x the torque (leaves up to ~2 N·m/kg), exported with the base's Q formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.ensemble import RandomForestRegressor

import forestgen


def base_and_bad_update(base_dir: Path, upd_dir: Path, base_name: str, upd_name: str, n_trees: int = 10):
    """(base export dir, base FixedPointForest, update export dir, update FixedPointForest)."""
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles

    ds = build_dataset(load_cycles(), FeatureConfig("study4"))
    train = ds.groups != "2014001"
    rf = RandomForestRegressor(n_estimators=n_trees, max_depth=6, random_state=0, n_jobs=1)
    rf.fit(ds.X[train], ds.y[train])
    res = forestgen.export(rf, base_dir, base_name, X_train=ds.X[train], feature_names=ds.config.names)
    bad = RandomForestRegressor(n_estimators=4, max_depth=5, random_state=1, n_jobs=1)
    bad.fit(ds.X[train], np.minimum(1.5 * ds.y[train], 1.95))
    ures = forestgen.export(bad, upd_dir, upd_name, input_frac_bits=list(res.forest.input_frac_bits),
                            leaf_frac_bits=res.forest.leaf_frac_bits, feature_names=ds.config.names)
    return base_dir, res.forest, upd_dir, ures.forest
