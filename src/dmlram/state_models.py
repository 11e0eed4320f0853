"""Model 2: classical regressors from the state window to the standardised action.

Input: the window's last `window.state_history` states (standardised with train statistics,
oldest first), plus their step-to-step differences (a velocity-like feature a tree cannot form
from the raw values on its own). Both are documented in README.
  rf  -> RandomForestRegressor, multi-output, on at most `state.rf.max_rows` train rows (a seeded
         subsample: a forest's memory and time grow with its rows, and past a few hundred
         thousand rows more of them barely change it)
  sgd -> StandardScaler + SGDRegressor per action dimension (the paper's "gradient descent")
"""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import RandomForestRegressor
from sklearn.linear_model import SGDRegressor
from sklearn.multioutput import MultiOutputRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from .windows import Windows, state_features


def make_regressor(name: str, state_params, seed: int):
    if name == "rf":
        p = state_params.rf
        return RandomForestRegressor(n_estimators=p.n_estimators, max_depth=p.max_depth,
                                     min_samples_leaf=p.min_samples_leaf, max_features=p.max_features,
                                     n_jobs=-1, random_state=seed)
    p = state_params.sgd
    return make_pipeline(StandardScaler(), MultiOutputRegressor(
        SGDRegressor(alpha=p.alpha, max_iter=p.max_iter, tol=p.tol, eta0=p.eta0, random_state=seed)))


class StateModel:
    def __init__(self, name: str, windows: Windows, state_params):
        self.name = name
        self.x = state_features(windows.state, windows.norm["state_history"])
        self.y = windows.target
        self.params = state_params
        self.fit_rows: list[dict] = []  # per fit: rows available and rows used

    def rows_for_fit(self, train_rows: np.ndarray, seed: int) -> np.ndarray:
        limit = self.params.rf.max_rows if self.name == "rf" else None
        if limit is None or len(train_rows) <= limit:
            return train_rows
        return np.sort(np.random.default_rng(seed).choice(train_rows, limit, replace=False))

    def fit(self, train_rows: np.ndarray, val_rows: np.ndarray, seed: int):
        rows = self.rows_for_fit(train_rows, seed)
        self.fit_rows.append({"available": int(len(train_rows)), "used": int(len(rows))})
        model = make_regressor(self.name, self.params, seed)  # no early stopping: val is unused
        return model.fit(self.x[rows], self.y[rows])

    def predict(self, model, rows: np.ndarray) -> np.ndarray:
        return model.predict(self.x[rows]).astype(np.float32)
