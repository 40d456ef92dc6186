"""Risk statistics of a sweep's results: failure probability with its interval, CVaR."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ._metrics import cvar
from ._sweep_store import SweepResult


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (default 95 %)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def risk_summary(result: SweepResult, metric: str = "rmse", mask: Any = None, alpha: float = 0.95) -> dict[str, float]:
    """Distribution statistics of one metric over the selected samples.

    The statistics of ``metric`` are over the samples that did not diverge (a diverged
    run has no finite metric); failures of every kind are counted in ``p_failed``.

    Returns:
        dict: ``n``, ``n_failed``, ``n_diverged``, ``p_failed`` and its 95 % Wilson
        interval ``p_failed_lo``/``p_failed_hi``, and over the finite values ``mean``,
        ``std``, ``median``, ``p95``, ``max`` and ``cvar`` (at ``alpha``).
    """
    mask = np.ones(len(result), bool) if mask is None else np.asarray(mask, bool)
    x = np.asarray(result[metric], float)[mask]
    failed = np.asarray(result["failed"])[mask]
    diverged = np.asarray(result["diverged"])[mask]
    fin = x[np.isfinite(x)]
    lo, hi = wilson_interval(int(failed.sum()), int(mask.sum()))
    out = {"n": int(mask.sum()), "n_failed": int(failed.sum()), "n_diverged": int(diverged.sum()),
           "p_failed": float(failed.mean()) if mask.any() else math.nan, "p_failed_lo": lo, "p_failed_hi": hi}
    if fin.size:
        out.update(mean=float(fin.mean()), std=float(fin.std(ddof=1)) if fin.size > 1 else 0.0,
                   median=float(np.median(fin)), p95=float(np.quantile(fin, 0.95)), max=float(fin.max()),
                   cvar=float(cvar(fin, alpha)))
    return out
