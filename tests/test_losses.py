"""PVP4Real's losses on hand-built batches against hand-computed values (learner/losses.py)."""

from __future__ import annotations

import pytest
import torch as th

from pvp4real.learner import losses as L


def make_batch(interventions: list[float], dones: list[float] | None = None) -> L.TransitionBatch:
    """4 rows; obs = row index (so callables can tell rows apart), actions chosen by hand."""
    n = len(interventions)
    flags = th.tensor(interventions).reshape(n, 1)
    return L.TransitionBatch(
        observations=th.arange(n, dtype=th.float32).reshape(n, 1),
        actions=th.tensor([[0.5, -0.5], [1.0, 0.0], [0.0, 0.25], [-1.0, 1.0]][:n]),
        novice_actions=th.tensor([[0.0, 0.0], [0.2, 0.2], [0.4, -0.4], [0.6, 0.6]][:n]),
        next_observations=th.arange(n, dtype=th.float32).reshape(n, 1) + 10,
        dones=th.tensor(dones or [0.0] * n).reshape(n, 1),
        interventions=flags,
        intervened_rows=th.nonzero(flags[:, 0] > 0.5).flatten(),
    )


# ------------------------------------------------------------------------------------------ TD target
def test_td_target_is_reward_free_min_of_twins_and_respects_done() -> None:
    batch = make_batch([1, 0, 1, 0], dones=[0, 0, 1, 0])
    policy = lambda s: th.full((s.shape[0], 2), 0.25)  # noqa: E731
    # twin targets Q1 = s' + Σa, Q2 = 2 s' − 1: the min switches between them across rows
    critic = lambda s, a: (s + a.sum(1, keepdim=True), 2 * s - 1)  # noqa: E731
    target = L.td_target(batch, policy, critic, gamma=0.5, noise_std=0.0, noise_clip=0.5)
    # s' = 10..13, Σa = 0.5 -> Q1 = 10.5, 11.5, 12.5, 13.5; Q2 = 19, 21, 23, 25 -> min = Q1; row 2 is done
    assert th.allclose(target.flatten(), th.tensor([0.5 * 10.5, 0.5 * 11.5, 0.0, 0.5 * 13.5]))
    swapped = lambda s, a: (2 * s - 1, s + a.sum(1, keepdim=True))  # noqa: E731
    assert th.allclose(L.td_target(batch, policy, swapped, 0.5, 0.0, 0.5), target)
    assert "rewards" not in L.TransitionBatch._fields  # there is no reward to add, by construction


def test_td_target_uses_the_target_policy_on_next_observations() -> None:
    batch = make_batch([0, 0, 0, 0])
    seen: list[th.Tensor] = []
    policy = lambda s: th.cat([s / 100, -s / 100], dim=1)  # noqa: E731

    def critic(s: th.Tensor, a: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        seen.append(a)
        return a[:, :1], a[:, :1] + 1

    target = L.td_target(batch, policy, critic, gamma=1.0, noise_std=0.0, noise_clip=0.5)
    assert th.allclose(seen[0], policy(batch.next_observations))
    assert th.allclose(target.flatten(), th.tensor([0.10, 0.11, 0.12, 0.13]))


def test_target_policy_smoothing_noise_is_clipped_and_actions_clamped() -> None:
    th.manual_seed(0)
    next_obs = th.zeros(2000, 1)
    actions = L.smoothed_target_actions(lambda s: th.full((s.shape[0], 2), 0.9), next_obs, noise_std=100.0,
                                        noise_clip=0.3)
    # with σ = 100 nearly every draw is clipped to ±0.3: 0.9 − 0.3 = 0.6 or 0.9 + 0.3 -> clamped to 1.0
    assert actions.min() >= 0.6 - 1e-6 and actions.max() <= 1.0
    at_bounds = th.isclose(actions, th.tensor(0.6)) | (actions == 1.0)
    assert at_bounds.float().mean() > 0.99
    assert th.isclose(actions, th.tensor(0.6)).float().mean() > 0.4  # both signs of the noise occur
    small = L.smoothed_target_actions(lambda s: th.zeros(s.shape[0], 2), next_obs, noise_std=0.1, noise_clip=0.3)
    assert small.abs().max() <= 0.3 + 1e-6 and small.std() > 0.05


# ------------------------------------------------------------------------------------------ critic loss
def hand_critic_values() -> tuple[list[th.Tensor], list[th.Tensor], th.Tensor]:
    q1 = th.tensor([[0.5], [2.0], [-1.0], [0.0]])
    q2 = th.tensor([[1.0], [0.0], [3.0], [1.0]])
    # Q(s, a_n) on the intervened rows 0 and 2 only
    qn1 = th.tensor([[0.0], [-2.0]])
    qn2 = th.tensor([[1.0], [-1.0]])
    target = th.tensor([[1.0], [1.0], [0.0], [2.0]])
    return [q1, q2], [qn1, qn2], target


def test_critic_loss_matches_hand_computed_values() -> None:
    batch = make_batch([1, 0, 1, 0])
    q, qn, target = hand_critic_values()
    loss, parts = L.critic_loss(batch, q, qn, target, proxy_value=1.0)
    td1 = (0.25 + 1.0 + 1.0 + 4.0) / 4  # (q1 − y)²
    td2 = (0.0 + 1.0 + 9.0 + 1.0) / 4  # (q2 − y)²
    # E[I·((Q(s,a_h) − 1)² + (Q(s,a_n) + 1)²)] over all 4 rows, rows 0 and 2 intervened
    proxy1 = ((0.5 - 1) ** 2 + (-1.0 - 1) ** 2 + (0.0 + 1) ** 2 + (-2.0 + 1) ** 2) / 4
    proxy2 = ((1.0 - 1) ** 2 + (3.0 - 1) ** 2 + (1.0 + 1) ** 2 + (-1.0 + 1) ** 2) / 4
    assert parts.td.item() == pytest.approx(td1 + td2)
    assert parts.proxy.item() == pytest.approx(proxy1 + proxy2)
    assert loss.item() == pytest.approx(td1 + td2 + proxy1 + proxy2)
    assert parts.q_human.item() == pytest.approx((0.5 - 1.0) / 2)
    assert parts.q_novice.item() == pytest.approx((0.0 - 2.0) / 2)


def test_proxy_value_follows_b() -> None:
    batch = make_batch([1, 0, 1, 0])
    q, qn, target = hand_critic_values()
    _, parts = L.critic_loss(batch, q, qn, target, proxy_value=2.0)
    proxy1 = ((0.5 - 2) ** 2 + (-1.0 - 2) ** 2 + (0.0 + 2) ** 2 + (-2.0 + 2) ** 2) / 4
    proxy2 = ((1.0 - 2) ** 2 + (3.0 - 2) ** 2 + (1.0 + 2) ** 2 + (-1.0 + 2) ** 2) / 4
    assert parts.proxy.item() == pytest.approx(proxy1 + proxy2)


def test_proxy_terms_touch_only_intervened_rows() -> None:
    batch = make_batch([1, 0, 1, 0])
    q, qn, target = hand_critic_values()
    q = [v.clone().requires_grad_(True) for v in q]
    total = th.autograd.grad(L.critic_loss(batch, q, qn, target)[0], q[0])[0]
    td_only = th.autograd.grad(sum(((v - target) ** 2).mean() for v in q), q[0])[0]
    proxy_grad = (total - td_only).flatten()
    assert proxy_grad[1] == 0 and proxy_grad[3] == 0  # non-intervened rows: TD only
    assert proxy_grad[0] != 0 and proxy_grad[2] != 0


def test_critic_loss_without_intervened_rows_is_pure_td() -> None:
    batch = make_batch([0, 0, 0, 0])
    q, _, target = hand_critic_values()
    empty = [th.zeros(0, 1), th.zeros(0, 1)]
    loss, parts = L.critic_loss(batch, q, empty, target)
    assert parts.proxy.item() == 0.0 and loss.item() == pytest.approx(parts.td.item())
    assert parts.q_human.item() == 0.0 and parts.q_novice.item() == 0.0


# ------------------------------------------------------------------------------------------ actor loss
POLICY_ACTIONS = th.tensor([[0.0, 0.0], [0.0, 0.0], [0.5, 0.25], [1.0, 1.0]])
Q1_PI = th.tensor([[1.0], [2.0], [3.0], [6.0]])


def test_bc_term_averages_over_intervened_rows_only() -> None:
    batch = make_batch([1, 0, 1, 0])
    _, parts = L.actor_loss(batch, POLICY_ACTIONS, Q1_PI, bc_weight=1.0, variant="pvp4real")
    # mean over the 2 action dimensions: row 0: ((0 − 0.5)² + (0 + 0.5)²) / 2 = 0.25;
    # row 2: ((0.5 − 0)² + (0.25 − 0.25)²) / 2 = 0.125; rows 1 and 3 ignored
    assert parts.bc.item() == pytest.approx((0.25 + 0.125) / 2)
    assert parts.q.item() == pytest.approx(-3.0)


@pytest.mark.parametrize("act_dim", [1, 2, 6])
def test_bc_term_is_the_mean_over_action_dimensions_so_it_does_not_grow_with_them(act_dim: int) -> None:
    # every dimension off by 0.5 (and one by 1.5): the reference's mse(...).mean(-1), not a sum
    policy = th.zeros(3, act_dim)
    human = th.full((3, act_dim), 0.5)
    human[1, 0] = 1.5
    expected = ((act_dim - 1) * 0.25 + 2.25) / act_dim  # row 1 only; rows 0 and 2 give 0.25
    assert L.bc_term(policy, human).item() == pytest.approx((0.25 + expected + 0.25) / 3)


@pytest.mark.parametrize(("variant", "expected"), [
    ("pvp4real", -3.0 + 2.0 * 0.1875),  # −E[Q1] + λ·BC, λ = 2
    ("pvp", -3.0),  # λ_BC = 0
    ("bc", 0.1875),  # BC only (weight not applied: it is the whole loss)
])
def test_each_variant_changes_exactly_its_terms(variant: str, expected: float) -> None:
    batch = make_batch([1, 0, 1, 0])
    loss, parts = L.actor_loss(batch, POLICY_ACTIONS, Q1_PI, bc_weight=2.0, variant=variant)
    assert loss.item() == pytest.approx(expected)
    assert parts.bc.item() == pytest.approx(0.1875)


def test_bc_variant_needs_no_q_and_survives_batches_without_human_rows() -> None:
    batch = make_batch([0, 0, 0, 0])
    actions = POLICY_ACTIONS.clone().requires_grad_(True)
    loss, parts = L.actor_loss(batch, actions, None, variant="bc")
    loss.backward()
    assert loss.item() == 0.0 and parts.bc.item() == 0.0
    assert actions.grad is not None and actions.grad.abs().sum() == 0
    with pytest.raises(ValueError, match="needs Q1"):
        L.actor_loss(batch, POLICY_ACTIONS, None, variant="pvp")


def test_unknown_variant_is_rejected() -> None:
    with pytest.raises(ValueError, match="variant"):
        L.check_variant("td3")
