"""How a depth map is scored against ground truth: AbsRel, delta1, RMSE and coverage."""

from __future__ import annotations

import numpy as np


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """AbsRel, delta1 (max ratio < 1.25) and RMSE (m) on pixels valid in both; coverage of valid GT."""
    ok_gt = np.isfinite(gt) & (gt > 0)
    ok = ok_gt & np.isfinite(pred) & (pred > 0)
    if not ok.any():
        return {"absrel": float("nan"), "delta1": float("nan"), "rmse_m": float("nan"), "coverage": 0.0}
    p, g = pred[ok].astype(np.float64), gt[ok].astype(np.float64)
    return {
        "absrel": float(np.mean(np.abs(p - g) / g)),
        "delta1": float(np.mean(np.maximum(p / g, g / p) < 1.25)),
        "rmse_m": float(np.sqrt(np.mean((p - g) ** 2))),
        "coverage": float(ok.sum() / ok_gt.sum()),
    }
