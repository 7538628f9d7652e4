"""PVP4Real's losses as pure functions of a typed batch (the paper's eqs. 3-7).

Critic (twin Q, reward-free TD3):
    J_Q = E[I·(|Q(s,a_h) − B|² + |Q(s,a_n) + B|²)] + E[|Q(s,a) − γ·min_j Q̂_j(s', π̂(s')+ε)·(1−done)|²]
with `a` the applied action (a_h where I = 1), summed over the twin critics as SB3's TD3 does.
Policy:
    J_π = −E[Q₁(s, π(s))] + λ_BC · E_I[mean_d (π(s) − a_h)²]   (BC averaged over intervened samples only)
The BC term averages over action dimensions, as the reference code's `mse(...).mean(-1)` does, so
λ_BC weighs the same whatever the action size.
Variants: `pvp` drops the BC term (λ_BC = 0), `bc` keeps only it; the critic loss is the same for all.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch as th

VARIANTS = ("pvp4real", "pvp", "bc")

Policy = Callable[[th.Tensor], th.Tensor]
Critic = Callable[[th.Tensor, th.Tensor], Sequence[th.Tensor]]
Observations = th.Tensor | dict[str, th.Tensor]  # a dict for Dict observation spaces (MultiInputPolicy)


class TransitionBatch(NamedTuple):
    """N transitions `(s, a_n, a_h, I, s', done)`; row tensors are [N, ...], flags are float [N, 1]."""

    observations: Observations
    actions: th.Tensor  # the applied action: a_h where intervened, a_n elsewhere
    novice_actions: th.Tensor  # a_n, the policy's own action, kept even while the human drove
    next_observations: Observations
    dones: th.Tensor  # 1 where s' is terminal: no bootstrap from it
    interventions: th.Tensor  # I
    intervened_rows: th.Tensor  # long [K]: the rows with I = 1 (precomputed by the sampler, no device sync)


class CriticLossParts(NamedTuple):
    td: th.Tensor
    proxy: th.Tensor
    q_human: th.Tensor  # mean Q1(s, a_h) over intervened rows (0 when none)
    q_novice: th.Tensor  # mean Q1(s, a_n) over intervened rows (0 when none)


class ActorLossParts(NamedTuple):
    q: th.Tensor  # −E[Q1(s, π(s))] (0 for the bc variant)
    bc: th.Tensor  # E_I[mean_d (π(s) − a_h)²] before weighting (0 when no row is intervened)


def check_variant(variant: str) -> str:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    return variant


def smoothed_target_actions(actor_target: Policy, next_observations: Observations, noise_std: float,
                            noise_clip: float) -> th.Tensor:
    """TD3's target policy smoothing: π̂(s') + clip(ε, ±c), ε ~ N(0, σ²), clamped to [-1, 1]."""
    actions = actor_target(next_observations)
    noise = th.randn_like(actions).mul_(noise_std).clamp_(-noise_clip, noise_clip)
    return (actions + noise).clamp(-1.0, 1.0)


def td_target(batch: TransitionBatch, actor_target: Policy, critic_target: Critic, gamma: float,
              noise_std: float, noise_clip: float) -> th.Tensor:
    """Reward-free TD target γ·min_j Q̂_j(s', π̂(s')+ε)·(1 − done), [N, 1]; call it under no_grad."""
    next_actions = smoothed_target_actions(actor_target, batch.next_observations, noise_std, noise_clip)
    next_q = th.cat(tuple(critic_target(batch.next_observations, next_actions)), dim=1)
    return gamma * (1.0 - batch.dones) * next_q.min(dim=1, keepdim=True).values


def critic_loss(batch: TransitionBatch, q_applied: Sequence[th.Tensor], q_novice: Sequence[th.Tensor],
                target: th.Tensor, proxy_value: float = 1.0) -> tuple[th.Tensor, CriticLossParts]:
    """TD on every row plus the proxy-value terms on the intervened rows.

    `q_applied[j]` is critic j's Q(s, a) on all N rows; `q_novice[j]` its Q(s, a_n) on
    `batch.intervened_rows` only. The proxy terms are E[I·(...)] over the whole batch.
    """
    n = batch.actions.shape[0]  # not observations: they may be a dict (MultiInputPolicy)
    rows = batch.intervened_rows
    td = sum(((q - target) ** 2).mean() for q in q_applied)
    proxy = sum((((q[rows] - proxy_value) ** 2).sum() + ((qn + proxy_value) ** 2).sum()) / n
                for q, qn in zip(q_applied, q_novice, strict=True))
    parts = CriticLossParts(td=td.detach(), proxy=proxy.detach(), q_human=_mean_or_zero(q_applied[0][rows]),
                            q_novice=_mean_or_zero(q_novice[0]))
    return td + proxy, parts


def actor_loss(batch: TransitionBatch, policy_actions: th.Tensor, q1_policy: th.Tensor | None,
               bc_weight: float = 1.0, variant: str = "pvp4real") -> tuple[th.Tensor, ActorLossParts]:
    """The variant's policy loss; `q1_policy` = Q1(s, π(s)) on all rows (unused, may be None, for `bc`)."""
    check_variant(variant)
    rows = batch.intervened_rows
    # Without human rows the term is a zero that keeps the graph: the step is a no-op, not an error.
    bc = bc_term(policy_actions[rows], batch.actions[rows]) if rows.numel() > 0 else policy_actions.sum() * 0.0
    if variant == "bc":
        return bc, ActorLossParts(q=th.zeros_like(bc.detach()), bc=bc.detach())
    if q1_policy is None:
        raise ValueError(f"variant {variant!r} needs Q1(s, pi(s))")
    q_term = -q1_policy.mean()
    weight = bc_weight if variant == "pvp4real" else 0.0
    loss = q_term + weight * bc if weight else q_term
    return loss, ActorLossParts(q=q_term.detach(), bc=bc.detach())


def bc_term(policy_actions: th.Tensor, human_actions: th.Tensor) -> th.Tensor:
    """Mean over rows of the mean squared error over action dimensions (the reference's `.mean(-1)`)."""
    return ((policy_actions - human_actions) ** 2).mean(dim=-1).mean()


def _mean_or_zero(values: th.Tensor) -> th.Tensor:
    return values.detach().mean() if values.numel() else values.new_zeros(())
