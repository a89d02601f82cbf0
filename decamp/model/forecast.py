"""Multi-world forecasting fine-tuning (paper section III-C): encoder → generator + scorer.

One set of K *scene-level* worlds per scene: world k gives every agent a trajectory, all
generated from (agent token ⊕ mode embedding k) by one MLP, and one score from (pooled scene
token ⊕ mode embedding k). The single-agent task (``task="single_agent"``, the paper's
Table II) is the same model on one agent: K trajectories of the focal track, scored from
(focal token ⊕ mode k); its outputs carry ``agent_index`` (B, 1), the focal row, so the
loss and the metrics read that row of the batch.

The score head: the paper's "linear prediction head" on Concat(Z_e, m_s) taken literally
is ``a·pool(Z_e) + b·m_k + c``, whose scene term is the same for every k and cancels in the
softmax, so the world probabilities could not depend on the scene. The head here is a
two-layer MLP on the same concatenation (its last layer is the linear head). With
``score_input="world"`` it also reads the world itself: the mean over the scene's agents of
the generator's hidden features for mode k (detached: the classification does not train
the generator), so a world is scored by what it predicts. ``world_prior`` adds a learnable
log-prior per world to its logit: how often world k wins over all scenes is then one
parameter, not something the head must build out of mode embeddings of std 0.02.

``score_norm="batch"`` standardises the scene context over the batch (BatchNorm without
affine; running statistics in eval) before the head reads it. The pooled token of a scene
is mostly what every scene shares (lanes, the final LayerNorm's scale): on the choice
family (tools/learnability/family.py) its spread over scenes is 3 % of its size, and
the head's gradient on the part that tells scenes apart drowns in the shared part's batch
noise, so the raw head stays at the marginal even where a linear probe of the same token
reads the branch at the Bayes rate (tools/learnability/probe.py).

Offsets are in ego-frame axes, in metres.
"""

from __future__ import annotations

from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# the finetune.* choice enums live in decamp.choices; imported here under their old home
from decamp.choices import (
    AgentSet,
    OffsetBase,
    ScoreInput,
    ScoreNorm,
    ScoreTarget,
    Task,
    Winner,
)
from decamp.constants import CURRENT_STEP, DT, FUTURE_STEPS
from decamp.data.batch import SceneBatch
from decamp.distributed import batch_world, global_sum, weighted_mean
from decamp.model.embedders import anchor_step
from decamp.model.encoder import SceneEncoder
from decamp.model.inputs import WinnerWeights, forecast_targets, winner_weights
from decamp.model.layers import (
    MLP,
    Float32Linear,
    Linear,
    init_tensor,
    init_weights,
    masked_mean,
    relu,
)
from decamp.params import FinetuneParams, ModelParams

#: Hidden width of the trajectory generator, in units of ``model.dim``.
GENERATOR_HIDDEN_FACTOR = 2
#: Coordinates per predicted point.
XY = 2


class ContextNorm(nn.BatchNorm1d):
    """BatchNorm of the score head's (B, D) scene context, without affine parameters.

    In training the statistics are the global batch's (:func:`~decamp.distributed.global_sum`
    over the DDP ranks inside the training step), so two ranks standardise as one process
    does; the running statistics follow them as in ``nn.BatchNorm1d`` (momentum, unbiased
    variance) and standardise in eval, and in a training batch of one scene, which has no
    spread to standardise by.
    """

    def __init__(self, dim: int):
        super().__init__(dim, affine=False)

    def forward(self, x: Tensor) -> Tensor:
        """(B, D) → (B, D)."""
        B, _ = x.shape
        if not self.training or B * batch_world() < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, eps=self.eps)
        x32 = x.float()
        count = global_sum(torch.full((), float(B), dtype=x32.dtype, device=x.device))
        mean = global_sum(x32.sum(0)) / count  # (D,)
        var = (global_sum((x32 * x32).sum(0)) / count - mean * mean).clamp(min=0.0)
        with torch.no_grad():
            assert self.running_mean is not None and self.running_var is not None
            m = self.momentum if self.momentum is not None else 0.1
            unbiased = var * count / (count - 1.0).clamp(min=1.0)
            self.running_mean.lerp_(mean.detach(), m)
            self.running_var.lerp_(unbiased.detach(), m)
            if self.num_batches_tracked is not None:
                self.num_batches_tracked.add_(1)
        return ((x32 - mean) * torch.rsqrt(var + self.eps)).to(x.dtype)


class WorldGenerator(nn.Module):
    """MLP on (agent token ⊕ mode embedding) → offsets from the agent's anchor.

    The first layer is a Linear on the concatenation, computed as
    ``W_a·agent + W_m·mode + b`` so the (B, K, N, 2D) concatenation is never built.
    """

    def __init__(self, dim: int, hidden: int, future_steps: int):
        super().__init__()
        self.future_steps = future_steps
        self.hidden_dim = hidden
        self.agent_in = Linear(dim, hidden)
        self.mode_in = Linear(dim, hidden, bias=False)
        self.hidden = Linear(hidden, hidden)
        self.out = Float32Linear(hidden, future_steps * XY)

    def forward(self, agents: Tensor, modes: Tensor) -> tuple[Tensor, Tensor]:
        """(B, N, D) agent tokens, (K, D) modes → offsets (B, K, N, future_steps, 2) and the
        last hidden features (B, K, N, hidden)."""
        B, N, _ = agents.shape
        K, _ = modes.shape
        H = self.hidden_dim
        h = self.agent_in(agents).unsqueeze(1) + self.mode_in(modes).view(1, K, 1, H)
        h = relu(self.hidden(relu(h.view(B * K * N, H))))  # one (B·K·N, H) matrix
        return self.out(h).view(B, K, N, self.future_steps, XY), h.view(B, K, N, H)


class MultiWorldForecaster(nn.Module):
    """The fine-tuning model: SceneEncoder (history + lanes), K worlds, scores.

    Args:
        params: model sizes (``model.*``).
        modes: K, the number of worlds (``finetune.modes``).
        future_steps: steps to predict (FUTURE_STEPS for AV2).
        trajectory_width / lane_width: embedder widths (see :class:`SceneEncoder`).
    """

    #: the scores' calibration (buffers): logits / score_temperature + score_bias, in eval
    score_temperature: Tensor
    score_bias: Tensor

    def __init__(
        self,
        params: ModelParams,
        modes: int,
        future_steps: int = FUTURE_STEPS,
        trajectory_width: int | None = None,
        lane_width: int | None = None,
        *,
        task: str = Task.MULTI_WORLD,
        offsets_from: str = OffsetBase.ANCHOR,
        score_input: str = ScoreInput.SCENE,
        world_prior: bool = False,
        score_norm: str = ScoreNorm.NONE,
    ):
        super().__init__()
        D = params.dim
        self.task = Task(task)
        self.offsets_from = OffsetBase(offsets_from)
        self.modes = modes
        self.future_steps = future_steps
        self.score_input = ScoreInput(score_input)
        self.encoder = SceneEncoder(params, trajectory_width, lane_width)
        self.mode_embedding = nn.Parameter(torch.empty(modes, D))
        hidden = GENERATOR_HIDDEN_FACTOR * D
        self.generator = WorldGenerator(D, hidden, future_steps)
        score_width = 2 * D + (hidden if self.score_input == ScoreInput.WORLD else 0)
        self.score_head = MLP(score_width, D, out_dim=1)
        self.generator.apply(init_weights)
        self.score_head.apply(init_weights)
        init_tensor(self.mode_embedding)
        # a learnable log-prior per world, added to its logit (0 at init: uniform)
        self.world_prior = nn.Parameter(torch.zeros(modes)) if world_prior else None
        self.context_norm = ContextNorm(D) if ScoreNorm(score_norm) == ScoreNorm.BATCH else None
        # the scores' post-fit calibration (logits / T + b, decamp/model/calibration.py),
        # applied in eval: identity until fine-tuning fits it; part of the model file
        self.register_buffer("score_temperature", torch.ones(()))
        self.register_buffer("score_bias", torch.zeros(modes))

    @classmethod
    def from_params(cls, model: ModelParams, finetune: FinetuneParams) -> MultiWorldForecaster:
        """The forecaster that ``model.*`` and ``finetune.*`` describe."""
        return cls(
            model,
            finetune.modes,
            task=finetune.task,
            offsets_from=finetune.offsets_from,
            score_input=finetune.score_input,
            world_prior=finetune.world_prior,
            score_norm=finetune.score_norm,
        )

    def set_score_calibration(self, temperature: float, bias: Tensor) -> None:
        """Set the scores' calibration: ``logits / temperature + bias`` ((K,) bias)."""
        if not temperature > 0:
            raise ValueError(f"score calibration: expected a temperature > 0, got {temperature}")
        if bias.shape != self.score_bias.shape:
            raise ValueError(
                f"score calibration: expected a bias of shape {tuple(self.score_bias.shape)}, "
                f"got {tuple(bias.shape)}"
            )
        self.score_temperature.fill_(temperature)
        self.score_bias.copy_(bias.to(self.score_bias))

    def _load_from_state_dict(  # type: ignore[no-untyped-def]
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
    ) -> None:
        """A model file from before the calibration buffers loads with the identity."""
        state_dict.setdefault(prefix + "score_temperature", torch.ones(()))
        state_dict.setdefault(prefix + "score_bias", torch.zeros(self.modes))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, errors
        )

    def _calibrates(self, calibrated: bool | None) -> bool:
        """Whether :meth:`forward` applies the score calibration: as ``calibrated`` says, or
        (None) in eval mode only."""
        return not self.training if calibrated is None else calibrated

    def forward(self, batch: SceneBatch, calibrated: bool | None = None) -> dict[str, Tensor]:
        """Predict K joint worlds per scene.

        Args:
            batch: padded scenes; only the history steps and lanes are read.
            calibrated: apply the scores' calibration; None = in eval mode only (training
                and its loss see the raw logits).

        Returns:
            ``trajectory`` (B, K, M, future_steps, 2) in the ego frame (anchor + offset),
            ``logits`` (B, K) world scores, ``agent_anchor`` (B, M, 2); M = N (every agent),
            or M = 1 for the single-agent task, which adds ``agent_index`` (B, 1): the
            batch row of the focal track (0 in a scene without one).
        """
        B, N, _, _ = batch.agent_position.shape
        K = self.modes
        scene = self.encoder(batch)
        agents = scene.tokens[:, :N]
        anchor, agent_valid = scene.anchors.agent, scene.valid[:, :N]
        out: dict[str, Tensor] = {}
        base = anchor.unsqueeze(2)  # (B, N, 1, 2): what the offsets are added to
        if self.offsets_from == OffsetBase.CONSTANT_VELOCITY:
            base = base + constant_velocity_prior(batch, self.future_steps)
        if self.task == Task.SINGLE_AGENT:
            index = batch.focal()[0].view(B, 1)  # (B, 1)
            agents = agents.gather(1, index.unsqueeze(-1).expand(B, 1, agents.shape[-1]))
            anchor = anchor.gather(1, index.unsqueeze(-1).expand(B, 1, XY))
            base = base.gather(1, index.view(B, 1, 1, 1).expand(B, 1, *base.shape[2:]))
            agent_valid = agent_valid.gather(1, index)
            out["agent_index"] = index
        M = agents.shape[1]
        offsets, hidden = self.generator(agents, self.mode_embedding)
        trajectory = offsets + base.unsqueeze(1)
        # the scene context of the score: the pooled scene, or the focal token itself
        context = agents[:, 0] if self.task == Task.SINGLE_AGENT else None
        if context is None:
            context = masked_mean(scene.tokens, scene.valid)
        if self.context_norm is not None:
            context = self.context_norm(context)  # (B, D), standardised over the batch
        parts = [
            context.unsqueeze(1).expand(B, K, -1),
            self.mode_embedding.unsqueeze(0).expand(B, K, -1),
        ]
        if self.score_input == ScoreInput.WORLD:
            w = agent_valid.to(hidden.dtype).view(B, 1, M, 1)
            # the score reads the world; its gradient does not reshape the generator
            world = hidden.detach()
            parts.append((world * w).sum(2) / w.sum(2).clamp(min=1.0))  # (B, K, hidden)
        logits = self.score_head(torch.cat(parts, dim=-1)).squeeze(-1)
        if self.world_prior is not None:
            logits = logits + self.world_prior
        if self._calibrates(calibrated):
            logits = logits / self.score_temperature + self.score_bias
        out.update(trajectory=trajectory, logits=logits, agent_anchor=anchor)
        return out


def constant_velocity_prior(batch: SceneBatch, future_steps: int) -> Tensor:
    """Each agent's displacement from its anchor under constant velocity (the kinematic
    prior the offsets may be learned around).

    The velocity is the track's own at its anchor step (:func:`anchor_step`), carried on
    for the time elapsed since then (an agent last seen before the current step has moved
    on by then); agents anchored in the future (no history) get no motion.

    Returns:
        (B, N, future_steps, 2) metres, ego frame.
    """
    B, N, _, _ = batch.agent_velocity.shape
    valid = batch.agent_valid & batch.agent_present.unsqueeze(-1)
    index = anchor_step(valid)  # (B, N)
    v = batch.agent_velocity.gather(2, index.view(B, N, 1, 1).expand(B, N, 1, XY)).squeeze(2)
    v = v * (index <= CURRENT_STEP).unsqueeze(-1).to(v.dtype)
    ahead = torch.arange(1, future_steps + 1, device=v.device, dtype=v.dtype)
    elapsed = (CURRENT_STEP - index).clamp(min=0).to(v.dtype).unsqueeze(-1) + ahead  # (B, N, T)
    return v.unsqueeze(2) * (elapsed * DT).unsqueeze(-1)


def forecast_rows(out: dict[str, Tensor], batch: SceneBatch) -> SceneBatch:
    """The batch restricted to the agent rows a forecast covers (``out["agent_index"]``,
    (B, M)); the batch itself when the forecast covers every agent. Scenes without a focal
    track get their single row marked absent, so no loss or metric reads it."""
    index = out.get("agent_index")
    if index is None:
        return batch
    B, M = index.shape
    has_focal = batch.focal()[1]

    def rows(x: Tensor) -> Tensor:
        shape = (B, M, *x.shape[2:])
        idx = index.view(B, M, *([1] * (x.dim() - 2))).expand(shape)
        return x.gather(1, idx)

    return replace(
        batch,
        agent_position=rows(batch.agent_position),
        agent_heading=rows(batch.agent_heading),
        agent_velocity=rows(batch.agent_velocity),
        agent_valid=rows(batch.agent_valid),
        agent_type=rows(batch.agent_type),
        agent_category=rows(batch.agent_category),
        agent_present=rows(batch.agent_present) & has_focal.view(B, 1),
        history_mask=None,
        future_mask=None,
        rows=None,  # the packing indices are the encoder's, of the full agent axis
        derived=None,  # and so are the loader's inputs and targets
    )


def winner_errors(
    dist: Tensor, valid: Tensor, agents: Tensor, winner: str
) -> tuple[Tensor, Tensor]:
    """Per-world scene error that picks k*, and which scenes have one.

    Args:
        dist: (B, K, N, T) metres from every world's point to the ground truth.
        valid: (B, N, T) bool, valid future steps of present agents.
        agents: (B, N) bool, the agents that count (``finetune.winner_agents``).
        winner: ``fde`` (mean over agents valid at the final step of their final error) or
            ``ade`` (mean over agents of their mean error over their valid steps).

    Returns:
        ``error`` (B, K) metres, and ``scene_ok`` (B,) bool: the scene has an agent to judge.
    """
    weights = winner_weights(valid, agents, winner, dist.dtype)
    return weighted_errors(dist, weights), weights.ok


def weighted_errors(dist: Tensor, weights: WinnerWeights) -> Tensor:
    """(B, K) scene error of every world: ``dist`` (B, K, N, T) averaged as ``weights``
    (:func:`~decamp.model.inputs.winner_weights`) say, over the final step (FDE) or the
    valid steps (ADE) and then the counted agents."""
    if weights.steps is None or weights.step_count is None:
        per_agent = dist[..., -1]  # (B, K, N)
    else:
        per_agent = (dist * weights.steps).sum(-1) / weights.step_count
    return (per_agent * weights.weight).sum(-1) / weights.denominator


def forecast_loss(
    out: dict[str, Tensor],
    batch: SceneBatch,
    huber_delta: float,
    *,
    winner: str = Winner.FDE,
    winner_agents: str = AgentSet.ALL,
    regress_agents: str = AgentSet.ALL,
    relax: float = 0.0,
    score_target: str = ScoreTarget.WINNER,
) -> dict[str, Tensor]:
    """Winner-takes-all fine-tuning loss (paper eq. 16, 19).

    ``k* = argmin_k`` of the scene error of :func:`winner_errors` (mean FDE by default, over
    ``winner_agents``); Huber (``huber_delta``) on ``F[k*]`` over the valid future steps of
    ``regress_agents`` (mean over steps and coordinates), plus cross-entropy of the logits
    against ``k*``. Scenes with no agent to judge have no ``k*`` and are left out. A
    single-agent forecast is judged on its focal row only (:func:`forecast_rows`).

    ``relax`` > 0 is the relaxed winner-takes-all of Rupprecht et al. (2017): the winner's
    Huber weighs ``1 − relax`` and every world's ``relax / K``, so a world that never wins
    still learns where the data are and can win later (against mode collapse).

    ``score_target="metric"`` trains the scores on another world than the regression's: the
    one AV2's multi-world metrics pick (least mean FDE over SCORED ∪ FOCAL), whose
    probability avgBrierMinFDE reads; scenes without such an agent valid at the final step
    are then left out of the classification term.

    Args:
        out: :meth:`MultiWorldForecaster.forward` output.
        batch: the batch, with future steps.
        huber_delta: ``finetune.huber_delta``.
        winner, winner_agents, regress_agents: ``finetune.*`` of the same names.
        relax: ``finetune.relaxed_wta``, in [0, 1).
        score_target: ``finetune.score_target`` (a :class:`ScoreTarget` value).

    Returns:
        ``{"loss", "regression", "classification", "min_fde"}`` scalars; ``min_fde`` (the
        mean over scenes of the least mean FDE over every agent valid at the final step, m)
        is detached, for logging.
    """
    batch = forecast_rows(out, batch)
    pred = out["trajectory"]
    _, K, _, Tf, _ = pred.shape
    t = forecast_targets(
        batch,
        winner=winner,
        winner_agents=winner_agents,
        regress_agents=regress_agents,
        score_target=score_target,
        future_steps=Tf,
    )
    # (B, K, N, T), computed once for every error that picks or reports a world
    with torch.no_grad():
        dist = torch.linalg.vector_norm(pred - t.target.unsqueeze(1), dim=-1)
    best = weighted_errors(dist, t.winner).argmin(dim=-1)  # (B,)
    sel = t.regressed  # (B, N, T)
    # Huber of every world, mean over coordinates: (B, K, N, T)
    huber = F.huber_loss(
        pred, t.target.unsqueeze(1).expand_as(pred), reduction="none", delta=huber_delta
    )
    huber = huber.mean(-1)
    # one-hot of k* (F.one_hot checks its input's range on the host on a CPU)
    is_best = (torch.arange(K, device=best.device) == best.unsqueeze(-1)).to(pred.dtype)
    # relaxed WTA: relax = 0 is the pure winner
    weight = is_best if relax == 0.0 else (1.0 - relax) * is_best + relax / K
    per_world = (huber * sel.unsqueeze(1)).sum(dim=(2, 3))  # (B, K)
    regression = weighted_mean((per_world * weight).sum(), t.regressed_count)
    score_best, score_ok, score_count = best, t.scene_ok, t.scene_count
    if t.metric is not None:
        score_best = weighted_errors(dist, t.metric).argmin(dim=-1)
        score_ok = t.metric.ok.to(pred.dtype)
        score_count = score_ok.sum()
    ce = F.cross_entropy(out["logits"].float(), score_best, reduction="none")
    classification = weighted_mean((ce * score_ok).sum(), score_count)
    fde = weighted_errors(dist, t.fde)
    min_fde = weighted_mean((fde.min(dim=-1).values * t.fde_ok).sum(), t.fde_count)
    return {
        "loss": regression + classification,
        "regression": regression,
        "classification": classification,
        "min_fde": min_fde,
    }
