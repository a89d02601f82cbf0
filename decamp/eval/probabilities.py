"""The world probabilities decamp reports (``eval.probabilities``): in the metrics' Brier
terms and in the AV2 submission.

A fine-tuned model's scores, softmaxed (and calibrated, when fine-tuning fitted the
calibration), are its *beliefs* ``q``: the probability of each world being the metric's best
world k*. The leaderboards rank by avgBrierMinFDE (multi-world) and brier-minFDE
(single-agent), which add ``(1 − p_k*)²`` for the *reported* probabilities ``p``. That
penalty reads the winner's probability only, so it is not a proper score: under beliefs
``q`` the expected penalty ``Σ_k q_k (1 − p_k)²`` is least at a sharper ``p`` than ``q``
(equal to it only when ``q`` is uniform). :func:`brier_optimal` is that ``p``, in closed
form (the Karush-Kuhn-Tucker conditions of the simplex-constrained problem):

* sort the worlds by belief, ``q_(1) ≥ … ≥ q_(K)``;
* keep the top ``m``, where ``m`` is the largest count with ``q_(m) > c_m``, for
  ``c_m = (m − 1) / Σ_{i≤m} 1 / q_(i)`` (the kept set is always such a prefix);
* then ``p_(i) = 1 − c_m / q_(i)`` for the kept worlds, and 0 for the others (Σ p = 1).

The ranking of the worlds is unchanged (``p`` is non-decreasing in ``q``), so is the top-1
world, and the score cross-entropy and top-1 hit still read the beliefs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from decamp.choices import Probabilities

#: Floor of a belief (a softmax that underflowed to 0): such a world is never kept.
BELIEF_FLOOR = 1e-12


def brier_optimal(beliefs: Any) -> np.ndarray:
    """The probabilities with the least expected Brier penalty under ``beliefs``.

    Args:
        beliefs: (S, K) non-negative world probabilities (normalised per scene here).

    Returns:
        (S, K) float64, each row summing to 1: ``argmin_p Σ_k q_k (1 − p_k)²`` over the
        simplex (see the module docstring).
    """
    q = np.maximum(np.asarray(beliefs, dtype=np.float64), BELIEF_FLOOR)
    S, K = q.shape
    q = q / q.sum(axis=1, keepdims=True)
    order = np.argsort(-q, axis=1, kind="stable")
    ranked = np.take_along_axis(q, order, axis=1)  # (S, K), descending
    counts = np.arange(1, K + 1)
    c = (counts - 1) / np.cumsum(1.0 / ranked, axis=1)  # (S, K): c_m for m = 1..K
    kept = (ranked > c).sum(axis=1)  # (S,): the kept set is a prefix (module docstring)
    c_kept = c[np.arange(S), kept - 1][:, None]
    ranked_p = np.where(counts <= kept[:, None], 1.0 - c_kept / ranked, 0.0)
    p = np.empty_like(ranked_p)
    np.put_along_axis(p, order, ranked_p, axis=1)
    return p / p.sum(axis=1, keepdims=True)


def reported(beliefs: np.ndarray, how: str) -> np.ndarray:
    """The probabilities decamp reports for ``beliefs`` (S, K): :func:`brier_optimal`
    (``brier``) or the beliefs themselves (``scores``); ``how`` an ``eval.probabilities``
    value."""
    if Probabilities(how) == Probabilities.BRIER:
        return brier_optimal(beliefs)
    return np.asarray(beliefs, dtype=np.float64)
