"""Multi-world (joint) and single-agent forecasting metrics, vectorised over padded scenes.

Semantics follow ``av2.datasets.motion_forecasting.eval.metrics`` and the AV2 multi-world
challenge (av2-api issue #154):

* the *scored* agents of a scene are its SCORED ∪ FOCAL tracks (the focal agent is always
  added to ``scored`` here);
* the *best world* ``k*`` of a scene is the world of least mean FDE over its scored agents
  (``argmin`` of av2's ``compute_world_fde``; ties go to the lowest index, as ``np.argmin``);
* AvgMinFDE / AvgMinADE are the best world's mean FDE / mean ADE, averaged over scenes;
  ``AvgMinADE_indep`` is the paper's eq. 21 / Forecast-MAE variant
  ``min_k mean_n ADE`` (never larger than AvgMinADE);
* ActorMR / ActorCR: share of scored agents, over all scenes, that miss (FDE > threshold,
  strict, as ``compute_world_misses``) / collide (``compute_world_collisions``) in the best
  world;
* avgBrierMinFDE: ``compute_world_brier_fde`` at ``k*``, i.e. best world's mean FDE plus
  ``(1 − p_k*)²``. The challenge requires per-scene probabilities summing to 1
  (``ChallengeSubmission`` rejects anything else), so probabilities are normalised per scene
  by default (``normalize_probabilities``), equal to av2 with ``normalize=True``. These
  are the *reported* probabilities (``prob``; decamp's evaluation passes the submission's,
  :mod:`decamp.eval.probabilities`);
* WorldCollisionRate: share of worlds (scene × k) in which two scored agents come closer
  than ``collision_threshold`` (1.0 m) at the same step, i.e. ``compute_world_collisions``
  ``.any(axis=0)``;
* single-agent metrics on the focal track (paper's Table II): ``minFDE = min_k FDE``,
  ``minADE = min_k ADE`` (independent min, Forecast-MAE), ``minADE_at_minFDE`` (AV2's
  single-agent convention: ADE of the min-FDE trajectory), ``MR`` (all K miss), and
  ``brierMinFDE`` (min FDE + (1 − p)² of that world);
* WinnerShareMin: the smallest share of scenes any one world is the best world of
  (:func:`winner_shares`); 0 when a world never wins (mode collapse), 1/K at most.

Whether the worlds differ and whether the scores read the scene (:data:`SCORE_KEYS`):

* WorldSpread: per scene, the mean over its scored agents and over the K(K − 1)/2 pairs of
  worlds of the distance between the two worlds' final positions of the agent (m); averaged
  over scenes. 0 when every world is the same;
* MeanWorldFDE: per scene, the mean over the K worlds of the world's mean FDE over the
  scored agents, averaged over scenes (= the mean over k of world k's AvgFDE);
  DiversityGain = 100 · (MeanWorldFDE − AvgMinFDE) / MeanWorldFDE, in %: how much closer the
  best world is than a world picked at random;
* ScoreCE: the mean over scenes of −log p_k*, the cross-entropy of the world probabilities
  on the best world k* (the model's own, ``beliefs``, when the reported ``prob`` are a
  decision made from them; normalised per scene by default); MarginalCE: the cross-entropy
  on k* of the best constant guess, the worlds' winner shares q_k on the same scenes
  (:func:`winner_shares`), i.e. their entropy −Σ q_k log q_k. No scene-blind probabilities
  do better on these scenes, so the marginal is estimated optimistically (in-sample): scores
  beat it only by reading the scene. MarginalCE_LOO is the fair twin: each scene scored by
  the add-one shares of the other scenes, ``(c_k − [k = k*] + 1) / (S − 1 + K)``
  (:func:`loo_marginal_cross_entropy`), what a constant learnt on other scenes pays;
* Top1Hit: share of scenes whose top-scored world (``argmax`` p, ties to the lowest index)
  is k*; MajorityShare: the largest winner share, the hit rate of always naming the most
  frequent winner.

Scenes with no scored agent are *excluded*: their per-scene values are NaN (best world −1)
and they count in no mean, rate or denominator. Scenes without a focal agent (focal index
−1) are excluded from the single-agent means only.

Scored agents must be observed at every future step (AV2 guarantees it for SCORED/FOCAL
tracks). With ``agent_valid`` given, a scored agent with a missing future step raises
(``invalid_policy="raise"``) or is dropped from the scored set (``"exclude"``; counted in
``num_excluded_agents``).

Batched evaluation: concatenate the ``per_scene`` dicts of several calls with
:func:`concat_per_scene` and summarise with :func:`aggregate_metrics`; the result equals
one call on all scenes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

#: AV2's default miss threshold (``compute_is_missed_prediction``), metres.
AV2_MISS_THRESHOLD_M = 2.0
#: AV2's default collision threshold (``compute_world_collisions``), metres.
AV2_COLLISION_THRESHOLD_M = 1.0
#: Elements of the pairwise-distance block computed at once for collisions (bounds memory).
COLLISION_BLOCK_ELEMENTS = 1 << 22
#: Focal index meaning "this scene has no focal agent".
NO_FOCAL = -1

#: Floor of a probability under a log (a softmax that underflowed to 0 costs −log of it).
PROB_FLOOR = 1e-12

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

#: Scalar summaries returned by :func:`aggregate_metrics` (the JSON-able part).
AGGREGATE_KEYS: tuple[str, ...] = (
    "AvgMinFDE",
    "AvgMinADE",
    "AvgMinADE_indep",
    "ActorMR",
    "avgBrierMinFDE",
    "ActorCR",
    "WorldCollisionRate",
    "minFDE",
    "minADE",
    "minADE_at_minFDE",
    "MR",
    "brierMinFDE",
    "WinnerShareMin",
    "WorldSpread",
    "MeanWorldFDE",
    "DiversityGain",
    "ScoreCE",
    "MarginalCE",
    "MarginalCE_LOO",
    "Top1Hit",
    "MajorityShare",
    "num_scenes",
    "num_evaluated_scenes",
    "num_scored_agents",
    "num_focal_scenes",
    "num_excluded_agents",
)
#: The aggregates that judge the scores against the worlds' marginal (see the module
#: docstring); meaningless for worlds that tie (constant velocity's K copies).
SCORE_KEYS: tuple[str, ...] = (
    "ScoreCE",
    "MarginalCE",
    "MarginalCE_LOO",
    "Top1Hit",
    "MajorityShare",
)


def _as_numpy(x: Any, dtype: npt.DTypeLike | None = None) -> np.ndarray:
    """numpy view of a numpy array or a torch tensor (detached, on CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _scene_names(scene_idx: np.ndarray, scenario_ids: Sequence[str] | None) -> str:
    """Readable list of (at most a few) offending scenes for error messages."""
    shown = scene_idx[:5].tolist()
    names = [scenario_ids[i] if scenario_ids is not None else f"scene {i}" for i in shown]
    more = f" (+{len(scene_idx) - len(shown)} more)" if len(scene_idx) > len(shown) else ""
    return ", ".join(names) + more


def focal_index(focal: Any, num_agents: int) -> IntArray:
    """Normalise a focal specification to one index per scene.

    Args:
        focal: (S,) integer agent row per scene (``NO_FOCAL`` = none) or (S, N) bool with at
            most one True per scene.
        num_agents: N, the padded agent count.

    Returns:
        (S,) int64 agent row of the focal track, ``NO_FOCAL`` where there is none.

    Raises:
        ValueError: if a mask has several focal agents or an index is out of range.
    """
    f = _as_numpy(focal)
    if f.dtype == np.bool_:
        if f.ndim != 2 or f.shape[1] != num_agents:
            raise ValueError(f"focal: expected (S, {num_agents}) bool, got {f.shape}")
        counts = f.sum(axis=1)
        if (counts > 1).any():
            bad = np.flatnonzero(counts > 1)
            raise ValueError(f"focal: several focal agents in {_scene_names(bad, None)}")
        return np.where(counts == 1, f.argmax(axis=1), NO_FOCAL).astype(np.int64)
    if f.ndim != 1 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(
            f"focal: expected (S,) integer indices or (S, N) bool, got {f.dtype} {f.shape}"
        )
    idx = f.astype(np.int64)
    if ((idx < NO_FOCAL) | (idx >= num_agents)).any():
        raise ValueError(f"focal: indices must lie in [{NO_FOCAL}, {num_agents}), got {idx}")
    return idx


def _agent_collisions(pred: FloatArray, scored: BoolArray, collision_threshold: float) -> BoolArray:
    """Whether each scored agent comes closer than the threshold to another scored agent.

    The rule of av2's ``compute_world_collisions``: in one world, agent i collides if its
    distance to any other scored agent at any common step is below the threshold.

    Args:
        pred: (S, K, N, T, 2) predicted worlds.
        scored: (S, N) bool.
        collision_threshold: metres.

    Returns:
        (S, K, N) bool, False for agents that are not scored.
    """
    S, K, N, T, _ = pred.shape
    M = int(scored.sum(axis=1).max(initial=0))
    collided = np.zeros((S, K, N), dtype=bool)
    if M < 2:
        return collided
    # Compact the scored agents to the front so the pairwise block is (M, M), not (N, N).
    order = np.argsort(~scored, axis=1, kind="stable")[:, :M]  # (S, M)
    valid = np.take_along_axis(scored, order, axis=1)  # (S, M)
    compact = np.take_along_axis(pred, order[:, None, :, None, None], axis=2)  # (S, K, M, T, 2)
    not_self = ~np.eye(M, dtype=bool)
    block = max(1, COLLISION_BLOCK_ELEMENTS // (K * M * M * T))
    threshold_sq = collision_threshold**2
    for start in range(0, S, block):  # blocks of scenes, bounded memory (not per scene)
        p = compact[start : start + block]
        v = valid[start : start + block]
        dx = p[:, :, :, None, :, 0] - p[:, :, None, :, :, 0]  # (b, K, M, M, T)
        dy = p[:, :, :, None, :, 1] - p[:, :, None, :, :, 1]
        closest_sq = (dx * dx + dy * dy).min(axis=-1)  # (b, K, M, M)
        pair = (v[:, :, None] & v[:, None, :] & not_self)[:, None]  # (b, 1, M, M)
        hit = ((closest_sq < threshold_sq) & pair).any(axis=-1)  # (b, K, M)
        rows = np.arange(start, start + p.shape[0])[:, None, None]
        cols = order[start : start + block][:, None, :]
        collided[rows, np.arange(K)[None, :, None], cols] = hit
    return collided


def _checked_probabilities(
    P: FloatArray, name: str, normalize: bool, scenario_ids: Sequence[str] | None
) -> FloatArray:
    """(S, K) world probabilities, finite and >= 0, normalised per scene when ``normalize``,
    none above 1; else a ValueError naming ``name`` and the scenes."""
    if not np.isfinite(P).all() or (P < 0).any():
        bad = np.flatnonzero(~np.isfinite(P).all(axis=1) | (P < 0).any(axis=1))
        raise ValueError(f"{name}: must be finite and >= 0 in {_scene_names(bad, scenario_ids)}")
    if normalize:
        total = P.sum(axis=1, keepdims=True)
        if (total <= 0).any():
            bad = np.flatnonzero(total[:, 0] <= 0)
            raise ValueError(f"{name}: zero total in {_scene_names(bad, scenario_ids)}")
        P = P / total
    if (P > 1).any():
        bad = np.flatnonzero((P > 1).any(axis=1))
        raise ValueError(f"{name}: above 1 in {_scene_names(bad, scenario_ids)}")
    return P


def per_scene_metrics(
    pred: Any,
    prob: Any,
    gt: Any,
    scored: Any,
    focal: Any,
    miss_threshold: float = AV2_MISS_THRESHOLD_M,
    agent_valid: Any = None,
    *,
    collision_threshold: float = AV2_COLLISION_THRESHOLD_M,
    normalize_probabilities: bool = True,
    invalid_policy: Literal["raise", "exclude"] = "raise",
    scenario_ids: Sequence[str] | None = None,
    beliefs: Any = None,
) -> dict[str, np.ndarray]:
    """Per-scene building blocks of every metric (see the module docstring).

    Args:
        pred: (S, K, N, T, 2) predicted worlds (numpy or torch), any frame shared with ``gt``.
        prob: (S, K) world probabilities (or unnormalised non-negative scores).
        gt: (S, N, T, 2) ground-truth futures.
        scored: (S, N) bool, SCORED ∪ FOCAL agent rows (padding False).
        focal: (S,) focal row per scene (``NO_FOCAL`` = none) or (S, N) bool.
        miss_threshold: metres; FDE strictly above it is a miss.
        agent_valid: (S, N, T) bool future validity, optional.
        collision_threshold: metres; closer than it is a collision.
        normalize_probabilities: divide ``prob`` by its per-scene sum first.
        invalid_policy: what to do with a scored agent missing future steps.
        scenario_ids: (S,) names used in error messages.
        beliefs: (S, K) the scores' own probabilities when ``prob`` is a decision made from
            them (:mod:`decamp.eval.probabilities`): the score cross-entropy and the top
            world read them, the Brier terms ``prob``; None = ``prob``. Checked and
            normalised as ``prob``.

    Returns:
        Arrays with a leading S axis: ``n_scored``, ``evaluated``, ``best_world`` (−1 when
        excluded), ``min_fde``, ``min_ade``, ``min_ade_indep``, ``brier_min_fde`` (NaN when
        excluded), ``n_missed``, ``n_collided`` (in the best world), ``world_collision``
        (S, K), ``n_excluded``, ``has_focal``, ``focal_min_fde``, ``focal_min_ade``,
        ``focal_min_ade_at_min_fde``, ``focal_brier_min_fde`` (NaN without focal),
        ``focal_missed``, ``world_spread`` (:func:`world_spread`), ``mean_world_fde`` (the
        mean over worlds of the world's mean FDE), ``score_nll`` (−log p_k*) (NaN when
        excluded) and ``top_world`` (``argmax_k`` p, −1 when excluded).

    Raises:
        ValueError: on mismatched shapes, non-finite values at scored agents, invalid
            probabilities, or (policy "raise") scored agents missing future steps — naming
            the scenes.
    """
    F = _as_numpy(pred, np.float64)
    Y = _as_numpy(gt, np.float64)
    P = _as_numpy(prob, np.float64)
    S, K, N, T, _ = F.shape
    if Y.shape != (S, N, T, 2):
        raise ValueError(f"gt: expected {(S, N, T, 2)} to match pred {F.shape}, got {Y.shape}")
    if P.shape != (S, K):
        raise ValueError(f"prob: expected {(S, K)}, got {P.shape}")
    Q = None if beliefs is None else _as_numpy(beliefs, np.float64)
    if Q is not None and Q.shape != (S, K):
        raise ValueError(f"beliefs: expected {(S, K)}, got {Q.shape}")
    mask = _as_numpy(scored, bool)
    if mask.shape != (S, N):
        raise ValueError(f"scored: expected {(S, N)}, got {mask.shape}")
    if scenario_ids is not None and len(scenario_ids) != S:
        raise ValueError(f"scenario_ids: expected {S} names, got {len(scenario_ids)}")
    if invalid_policy not in ("raise", "exclude"):
        raise ValueError(f"invalid_policy: expected 'raise' or 'exclude', got {invalid_policy!r}")
    f_idx = focal_index(focal, N)
    has_focal = f_idx != NO_FOCAL
    rows = np.arange(S)
    mask = mask.copy()
    mask[rows[has_focal], f_idx[has_focal]] = True  # scored = SCORED ∪ FOCAL

    n_excluded = np.zeros(S, dtype=np.int64)
    if agent_valid is not None:
        V = _as_numpy(agent_valid, bool)
        if V.shape != (S, N, T):
            raise ValueError(f"agent_valid: expected {(S, N, T)}, got {V.shape}")
        incomplete = mask & ~V.all(axis=-1)  # (S, N)
        if incomplete.any():
            bad = np.flatnonzero(incomplete.any(axis=1))
            if invalid_policy == "raise":
                raise ValueError(
                    f"agent_valid: scored agents missing future steps in "
                    f"{_scene_names(bad, scenario_ids)}; AV2 scores only fully observed tracks"
                )
            n_excluded = incomplete.sum(axis=1).astype(np.int64)
            mask &= ~incomplete
            has_focal &= ~incomplete[rows, np.maximum(f_idx, 0)]

    finite = np.isfinite(F).all(axis=(-1, -2)).all(axis=1) & np.isfinite(Y).all(axis=(-1, -2))
    if (mask & ~finite).any():
        bad = np.flatnonzero((mask & ~finite).any(axis=1))
        raise ValueError(
            f"pred/gt: non-finite values at scored agents in {_scene_names(bad, scenario_ids)}"
        )
    P = _checked_probabilities(P, "prob", normalize_probabilities, scenario_ids)
    if Q is not None:
        Q = _checked_probabilities(Q, "beliefs", normalize_probabilities, scenario_ids)
    else:
        Q = P

    # Padded / unscored rows may hold anything (even NaN): zero them before any arithmetic.
    m5 = mask[:, None, :, None, None]
    F = np.where(m5, F, 0.0)
    Y = np.where(mask[:, :, None, None], Y, 0.0)
    err = np.linalg.norm(F - Y[:, None], axis=-1)  # (S, K, N, T)
    fde = err[..., -1]  # (S, K, N)
    ade = err.mean(axis=-1)  # (S, K, N)

    n_scored = mask.sum(axis=1).astype(np.int64)  # (S,)
    evaluated = n_scored > 0
    denom = np.maximum(n_scored, 1)[:, None].astype(np.float64)
    m3 = mask[:, None, :]
    world_fde = np.where(m3, fde, 0.0).sum(axis=-1) / denom  # (S, K)
    world_ade = np.where(m3, ade, 0.0).sum(axis=-1) / denom  # (S, K)
    best = world_fde.argmin(axis=1)  # (S,)
    nan = np.full(S, np.nan)
    min_fde = np.where(evaluated, world_fde[rows, best], nan)
    min_ade = np.where(evaluated, world_ade[rows, best], nan)
    min_ade_indep = np.where(evaluated, world_ade.min(axis=1), nan)
    brier = np.where(evaluated, world_fde[rows, best] + np.square(1.0 - P[rows, best]), nan)

    spread = np.where(evaluated, world_spread(F[:, :, :, -1], mask), nan)
    mean_world_fde = np.where(evaluated, world_fde.mean(axis=1), nan)
    score_nll = np.where(evaluated, -np.log(np.maximum(Q[rows, best], PROB_FLOOR)), nan)
    top_world = np.where(evaluated, Q.argmax(axis=1), -1).astype(np.int64)

    best_fde = fde[rows, best]  # (S, N)
    n_missed = ((best_fde > miss_threshold) & mask).sum(axis=1).astype(np.int64)
    collided = _agent_collisions(F, mask, collision_threshold)  # (S, K, N)
    n_collided = collided[rows, best].sum(axis=1).astype(np.int64)
    world_collision = collided.any(axis=-1) & evaluated[:, None]  # (S, K)

    fi = np.maximum(f_idx, 0)
    focal_fde = fde[rows, :, fi]  # (S, K)
    focal_ade = ade[rows, :, fi]  # (S, K)
    focal_best = focal_fde.argmin(axis=1)
    focal_min_fde = np.where(has_focal, focal_fde.min(axis=1), nan)
    focal_min_ade = np.where(has_focal, focal_ade.min(axis=1), nan)
    focal_ade_at = np.where(has_focal, focal_ade[rows, focal_best], nan)
    focal_brier = np.where(
        has_focal, focal_fde[rows, focal_best] + np.square(1.0 - P[rows, focal_best]), nan
    )
    focal_missed = has_focal & (focal_fde.min(axis=1) > miss_threshold)

    return {
        "n_scored": n_scored,
        "evaluated": evaluated,
        "best_world": np.where(evaluated, best, -1).astype(np.int64),
        "min_fde": min_fde,
        "min_ade": min_ade,
        "min_ade_indep": min_ade_indep,
        "brier_min_fde": brier,
        "n_missed": n_missed,
        "n_collided": n_collided,
        "world_collision": world_collision,
        "n_excluded": n_excluded,
        "has_focal": has_focal,
        "focal_min_fde": focal_min_fde,
        "focal_min_ade": focal_min_ade,
        "focal_min_ade_at_min_fde": focal_ade_at,
        "focal_brier_min_fde": focal_brier,
        "focal_missed": focal_missed,
        "world_spread": spread,
        "mean_world_fde": mean_world_fde,
        "score_nll": score_nll,
        "top_world": top_world,
    }


def world_spread(final: FloatArray, scored: BoolArray) -> FloatArray:
    """How far apart the worlds put the scored agents at the final step.

    Args:
        final: (S, K, N, 2) every world's final position of every agent.
        scored: (S, N) bool, the agents that count.

    Returns:
        (S,) the mean over scored agents and over the K(K − 1)/2 pairs of worlds of the
        distance between the pair's final positions (m); 0 for K = 1 or no scored agent.
    """
    S, K, _N, _ = final.shape
    if K < 2:
        return np.zeros(S)
    pairs = np.linalg.norm(final[:, :, None] - final[:, None], axis=-1)  # (S, K, K, N)
    per_agent = pairs.sum(axis=(1, 2)) / (K * (K - 1))  # both orders of each pair, (S, N)
    count = np.maximum(scored.sum(axis=1), 1)
    return np.where(scored, per_agent, 0.0).sum(axis=1) / count


def concat_per_scene(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate the per-scene dicts of several batches along the scene axis.

    Args:
        parts: outputs of :func:`per_scene_metrics` with the same K.

    Returns:
        One per-scene dict over all scenes.
    """
    if not parts:
        raise ValueError("concat_per_scene: no batches given")
    return {key: np.concatenate([p[key] for p in parts], axis=0) for key in parts[0]}


def _mean(values: np.ndarray, where: np.ndarray) -> float:
    """Mean over the selected entries; NaN when nothing is selected."""
    n = int(where.sum())
    return float(values[where].sum() / n) if n else float("nan")


def aggregate_metrics(per_scene: dict[str, np.ndarray]) -> dict[str, float]:
    """Dataset-level metrics from per-scene building blocks.

    Args:
        per_scene: output of :func:`per_scene_metrics` or :func:`concat_per_scene`.

    Returns:
        One float per key of :data:`AGGREGATE_KEYS` (NaN where nothing was evaluated).
    """
    ev = per_scene["evaluated"]
    fo = per_scene["has_focal"]
    n_agents = int(per_scene["n_scored"].sum())
    per_agent = float(n_agents) if n_agents else float("nan")
    worlds = per_scene["world_collision"][ev]
    shares = winner_shares(per_scene)
    min_fde = _mean(per_scene["min_fde"], ev)
    mean_world = _mean(per_scene["mean_world_fde"], ev)
    return {
        "AvgMinFDE": min_fde,
        "AvgMinADE": _mean(per_scene["min_ade"], ev),
        "AvgMinADE_indep": _mean(per_scene["min_ade_indep"], ev),
        "ActorMR": float(per_scene["n_missed"].sum()) / per_agent,
        "avgBrierMinFDE": _mean(per_scene["brier_min_fde"], ev),
        "ActorCR": float(per_scene["n_collided"].sum()) / per_agent,
        "WorldCollisionRate": float(worlds.mean()) if worlds.size else float("nan"),
        "minFDE": _mean(per_scene["focal_min_fde"], fo),
        "minADE": _mean(per_scene["focal_min_ade"], fo),
        "minADE_at_minFDE": _mean(per_scene["focal_min_ade_at_min_fde"], fo),
        "MR": _mean(per_scene["focal_missed"].astype(np.float64), fo),
        "brierMinFDE": _mean(per_scene["focal_brier_min_fde"], fo),
        "WinnerShareMin": float(shares.min()) if ev.any() else float("nan"),
        "WorldSpread": _mean(per_scene["world_spread"], ev),
        "MeanWorldFDE": mean_world,
        "DiversityGain": diversity_gain(mean_world, min_fde),
        "ScoreCE": _mean(per_scene["score_nll"], ev),
        "MarginalCE": marginal_cross_entropy(shares) if ev.any() else float("nan"),
        "MarginalCE_LOO": (
            loo_marginal_cross_entropy(shares * float(ev.sum())) if ev.any() else float("nan")
        ),
        "Top1Hit": _mean((per_scene["top_world"] == per_scene["best_world"]).astype(float), ev),
        "MajorityShare": float(shares.max()) if ev.any() else float("nan"),
        "num_scenes": float(len(ev)),
        "num_evaluated_scenes": float(ev.sum()),
        "num_scored_agents": float(n_agents),
        "num_focal_scenes": float(fo.sum()),
        "num_excluded_agents": float(per_scene["n_excluded"].sum()),
    }


def winner_shares(per_scene: dict[str, np.ndarray]) -> np.ndarray:
    """(K,) share of the evaluated scenes whose best world is world k (sums to 1).

    A mode-collapsed model has one world winning nearly every scene; its smallest share
    (``WinnerShareMin`` of :func:`aggregate_metrics`) is then 0.
    """
    ev = per_scene["evaluated"]
    K = per_scene["world_collision"].shape[1]
    counts = np.bincount(per_scene["best_world"][ev], minlength=K).astype(np.float64)
    return counts / max(float(ev.sum()), 1.0)


def marginal_cross_entropy(shares: FloatArray) -> float:
    """Cross-entropy on k* of constant probabilities equal to the winner shares.

    Args:
        shares: (K,) share of scenes each world wins (sums to 1).

    Returns:
        ``−Σ_k q_k log q_k`` (nats; 0 log 0 = 0): the least cross-entropy any constant
        probabilities reach on the scenes the shares were counted on.
    """
    q = shares[shares > 0]
    return float(-(q * np.log(q)).sum())


def loo_marginal_cross_entropy(counts: FloatArray) -> float:
    """Leave-one-out cross-entropy on k* of constant, add-one smoothed winner shares.

    Scene s (best world k*_s) is scored with the shares of the other S − 1 scenes plus one
    win for every world, ``(c_k − [k = k*_s] + 1) / (S − 1 + K)``; for k = k*_s that is
    ``c_k / (S − 1 + K)``, so the mean over scenes is ``−Σ_k (c_k / S) log(c_k / (S − 1 + K))``.

    Args:
        counts: (K,) scenes each world wins, S = their sum >= 1.

    Returns:
        The cross-entropy in nats; never below :func:`marginal_cross_entropy` of the shares.
    """
    K = counts.shape[0]
    S = float(counts.sum())
    c = counts[counts > 0]
    return float(-(c / S * np.log(c / (S - 1 + K))).sum())


def diversity_gain(mean_world_fde: float, min_fde: float) -> float:
    """How much lower the best world's error is than the mean world's, in % of the latter:
    ``100 · (mean − min) / mean``; NaN when the mean is not positive."""
    if not mean_world_fde > 0:
        return float("nan")
    return 100.0 * (mean_world_fde - min_fde) / mean_world_fde


def multiworld_metrics(
    pred: Any,
    prob: Any,
    gt: Any,
    scored: Any,
    focal: Any,
    miss_threshold: float = AV2_MISS_THRESHOLD_M,
    agent_valid: Any = None,
    *,
    collision_threshold: float = AV2_COLLISION_THRESHOLD_M,
    normalize_probabilities: bool = True,
    invalid_policy: Literal["raise", "exclude"] = "raise",
    scenario_ids: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Every metric of the evaluation on one set of padded scenes.

    Args: as :func:`per_scene_metrics`.

    Returns:
        The floats of :func:`aggregate_metrics` (keys :data:`AGGREGATE_KEYS`) and
        ``"per_scene"``: the dict of :func:`per_scene_metrics`.
    """
    per_scene = per_scene_metrics(
        pred,
        prob,
        gt,
        scored,
        focal,
        miss_threshold,
        agent_valid,
        collision_threshold=collision_threshold,
        normalize_probabilities=normalize_probabilities,
        invalid_policy=invalid_policy,
        scenario_ids=scenario_ids,
    )
    return {**aggregate_metrics(per_scene), "per_scene": per_scene}
