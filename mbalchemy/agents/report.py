"""Summaries of episode returns: mean, standard error, per-trial means."""

from __future__ import annotations

import numpy as np


def summarize(returns, trial_returns=None) -> dict:
  """Mean +- standard error (ddof=1) of episode returns, and per-trial means.

  Args:
    returns: float[N] episode returns.
    trial_returns: optional float[N, 10].

  Returns:
    {"n", "mean", "se", "std"} and, with trial_returns, "per_trial" (10 means).
  """
  returns = np.asarray(returns, np.float64)
  n = int(returns.size)
  std = float(returns.std(ddof=1)) if n > 1 else float("nan")
  out = {"n": n, "mean": float(returns.mean()), "se": std / np.sqrt(n) if n > 1 else float("nan"),
         "std": std}
  if trial_returns is not None:
    out["per_trial"] = [float(x) for x in np.asarray(trial_returns, np.float64).mean(0)]
  return out
