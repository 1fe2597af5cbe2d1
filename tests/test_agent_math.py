"""The learner's mathematics on fixed tensors: networks, optimisers, SGLD, averaging, targets."""

import math

import numpy as np
import pytest
import torch

from skyshield.agents.algorithms import make_spec
from skyshield.agents.policy import member_modules
from skyshield.agents.population import Population
from skyshield.agents.stacked import (
    LangevinSGD,
    StackedAdam,
    critic_forward,
    hidden_precision,
)
from skyshield.config import PRESETS

CONFIG = PRESETS["smoke"].replace(hidden=(8, 8))


def _population(*members, config=CONFIG):
    return Population([make_spec(a, seed, alpha) for a, alpha, seed in members], config)


def test_stacked_forward_equals_each_member_as_a_torch_module():
    pop = _population(("ddpg", None, 0), ("ar-ddpg", 0.3, 1), ("pr-mdp", 0.2, 2))
    z = torch.randn(3, 5, 9)
    a = torch.rand(3, 5, 3) * 2 - 1
    mu, nu, q = pop.actor(z), pop.adversary(z), critic_forward(pop.critic, z, a)
    for m in range(3):
        actor, adversary, critic = member_modules(pop, m)
        assert torch.allclose(actor(z[m]), mu[m], atol=1e-6)
        assert torch.allclose(critic(z[m], a[m]), q[m], atol=1e-6)
        if adversary is not None:
            assert torch.allclose(adversary(z[m]), nu[m], atol=1e-6)


def test_member_initialisation_depends_on_its_own_seed_only():
    alone = _population(("ar-ddpg", 0.2, 7))
    crowd = _population(("ddpg", None, 3), ("ar-ddpg", 0.2, 7))
    for a, b in zip(alone.critic.params, crowd.critic.params, strict=True):
        assert torch.equal(a[0], b[1])
    assert not torch.equal(crowd.critic.params[0][0], crowd.critic.params[0][1])


def test_stacked_adam_equals_torch_adam_and_masked_members_do_not_move():
    torch.manual_seed(0)
    w = torch.randn(2, 4, 3)
    ours = StackedAdam([w.clone()], lr=0.01)
    ref = [torch.nn.Parameter(w[m].clone()) for m in range(2)]
    opt = torch.optim.Adam(ref, lr=0.01)
    for _ in range(5):
        g = torch.randn(2, 4, 3)
        ours.step([g])
        for m in range(2):
            ref[m].grad = g[m].clone()
        opt.step()
    for m in range(2):
        assert torch.allclose(ours.params[0][m], ref[m].detach(), atol=1e-6)
    frozen = ours.params[0][1].clone()
    ours.step([torch.randn(2, 4, 3)], mask=torch.tensor([True, False]))
    assert torch.equal(ours.params[0][1], frozen) and ours.steps.tolist() == [6.0, 5.0]


def test_adam_moments_of_a_dead_parameter_reach_zero_without_subnormals():
    """A gradient that stops (a dead ReLU unit's) leaves moments that decay geometrically;
    they are stored as zero once below float32's smallest normal, never as subnormals, and
    the parameters still follow torch's Adam."""
    torch.manual_seed(2)
    w = torch.randn(1, 5, 4)
    ours = StackedAdam([w.clone()], lr=0.01)
    ref = torch.nn.Parameter(w[0].clone())
    opt = torch.optim.Adam([ref], lr=0.01)
    tiny = torch.finfo(torch.float32).tiny

    def subnormal(t):
        return bool(((t != 0) & (t.abs() < tiny)).any())

    torch_had_subnormals = False
    for step in range(1200):
        g = torch.randn(1, 5, 4) * 1e-3 if step < 3 else torch.zeros(1, 5, 4)
        ours.step([g])
        ref.grad = g[0].clone()
        opt.step()
        assert not subnormal(ours.exp_avg[0]) and not subnormal(ours.exp_avg_sq[0])
        torch_had_subnormals |= subnormal(opt.state[ref]["exp_avg"])
    assert torch_had_subnormals  # the case the rule is for
    assert torch.equal(ours.exp_avg[0], torch.zeros_like(w))
    assert torch.allclose(ours.params[0][0], ref.detach(), atol=1e-6)


def test_langevin_sgd_without_noise_is_torch_sgd_with_momentum_and_weight_decay():
    torch.manual_seed(1)
    w = torch.randn(1, 3, 2)
    ours = LangevinSGD([w.clone()], lr=0.01, momentum=0.9, weight_decay=5e-4, psi=torch.zeros(1))
    ref = torch.nn.Parameter(w[0].clone())
    opt = torch.optim.SGD([ref], lr=0.01, momentum=0.9, weight_decay=5e-4)
    for _ in range(4):
        g = torch.randn(1, 3, 2)
        ours.step([g], noise=[torch.randn(1, 3, 2)])
        ref.grad = g[0].clone()
        opt.step()
    assert torch.allclose(ours.params[0][0], ref.detach(), atol=1e-6)


def test_sgld_moments_update_matches_hand_computed_steps():
    # Loss θ² (gradient 2θ), ρ = 0.5, ψ = 0.1, η = 0.1, no momentum or decay; ξ = +1 then −1.
    #   step 1: g = 2,    μ = 1,    C = 0.5·(2−1)(2−0) = 1,          ζ = 1 + 1 = 2,
    #           d = 2 + 0.1·2 = 2.2,                                  θ = 1 − 0.22 = 0.78
    #   step 2: g = 1.56, μ = 1.28, C = 0.5·1 + 0.5·0.28·0.56 = 0.5784, ζ = 1.28 − √0.5784,
    #           θ = 0.78 − 0.1·(1.56 + 0.1·ζ)
    theta = torch.ones(1, 1, 1)
    opt = LangevinSGD(
        [theta],
        lr=0.1,
        momentum=0.0,
        weight_decay=0.0,
        psi=torch.tensor([0.1]),
        preconditioner="moments",
        decay=0.5,
    )
    opt.step([2 * theta.clone()], noise=[torch.ones(1, 1, 1)])
    assert theta.item() == pytest.approx(0.78, abs=1e-6)
    opt.step([2 * theta.clone()], noise=[-torch.ones(1, 1, 1)])
    zeta = 1.28 - math.sqrt(0.5784)
    assert theta.item() == pytest.approx(0.78 - 0.1 * (1.56 + 0.1 * zeta), abs=1e-6)


def test_sgld_rmsprop_option_matches_hand_computed_step():
    # v = 0.5·0 + 0.5·4 = 2, d = 2/(√2 + 1e-8) + 0.1·√(2/(0.1·(√2 + 1e-8)))·1
    theta = torch.ones(1, 1, 1)
    opt = LangevinSGD(
        [theta],
        lr=0.1,
        momentum=0.0,
        weight_decay=0.0,
        psi=torch.tensor([0.1]),
        preconditioner="rmsprop",
        decay=0.5,
    )
    opt.step([torch.full((1, 1, 1), 2.0)], noise=[torch.ones(1, 1, 1)])
    d = 2 / math.sqrt(2) + 0.1 * math.sqrt(2 / (0.1 * math.sqrt(2)))
    assert theta.item() == pytest.approx(1 - 0.1 * d, abs=1e-5)


def test_parameter_averaging_follows_eqs_d11_d12(monkeypatch):
    """Replace the gradient step by θ^{k+1} = θ^k + 1 and check the bookkeeping by hand."""
    config = CONFIG.replace(inner_steps=2, averaging=0.9)
    pop = _population(("ar-ddpg", 0.2, 0), config=config)
    outer0 = pop.actor.params[0].clone()
    mean0 = pop.actor_mean.params[0].clone()

    def fake_step(mask, adversary_turn):
        with torch.no_grad():
            for p in pop.actor_inner.params:
                p.add_(1.0)

    monkeypatch.setattr(pop, "_gradient_step", fake_step)
    pop.update(np.array([True]))
    beta = 0.9
    inner1, inner2 = outer0 + 1, outer0 + 2  # θ^(1) = θ_t, then two steps
    mean = (1 - beta) * mean0 + beta * inner1  # eq D11 after k = 1
    mean = (1 - beta) * mean + beta * inner2  # after k = 2
    outer = (1 - beta) * outer0 + beta * mean  # eq D12
    assert torch.allclose(pop.actor_inner.params[0], inner2, atol=1e-5)
    assert torch.allclose(pop.actor_mean.params[0], mean, atol=1e-5)
    assert torch.allclose(pop.actor.params[0], outer, atol=1e-5)


def test_soft_targets_move_by_tau():
    pop = _population(("ddpg", None, 0))
    target0 = pop.critic_target.params[0].clone()
    with torch.no_grad():
        pop.critic.params[0].add_(1.0)
    pop.critic_target.lerp_(pop.critic, torch.tensor([CONFIG.tau]))
    online = pop.critic.params[0]
    assert torch.allclose(
        pop.critic_target.params[0], (1 - CONFIG.tau) * target0 + CONFIG.tau * online, atol=1e-6
    )


def test_critic_targets_mixed_and_probabilistic_on_fixed_tensors():
    pop = _population(("ar-ddpg", 0.3, 0), ("pr-mdp", 0.4, 1), ("ddpg", None, 2))
    gen = torch.Generator().manual_seed(5)
    r = torch.randn(3, 6, generator=gen)
    z_next = torch.randn(3, 6, 9, generator=gen)
    done = (torch.rand(3, 6, generator=gen) < 0.3).float()
    y = pop.critic_targets(r, z_next, done)
    gamma = CONFIG.gamma
    for m, alpha in enumerate((0.3, 0.4, 0.0)):
        mu = pop.actor_target(z_next)[m]
        nu = pop.adversary_target(z_next)[m]
        q = lambda a, m=m: critic_forward(pop.critic_target, z_next, a)[m]  # noqa: E731
        if m == 1:  # PR-MDP: expectation over who acts
            q_next = (1 - alpha) * q(pop.actor_target(z_next)) + alpha * q(
                pop.adversary_target(z_next)
            )
        else:  # eq D6: the mixed action (μ alone for DDPG)
            mixed = pop.actor_target(z_next).clone()
            mixed[m] = (1 - alpha) * mu + alpha * nu
            q_next = q(mixed)
        expected = r[m] + gamma * (1 - done[m]) * q_next
        assert torch.allclose(y[m], expected, atol=1e-5)


def test_player_objective_per_kind_and_its_gradients_are_each_members_alone():
    """Mixed, PR-MDP and adversary-less members in one population: each member's J follows
    its own formula, and its gradients are those it gets in a population of its own."""
    members = (("ar-ddpg", 0.3, 0), ("pr-mdp", 0.4, 1), ("ddpg", None, 2), ("nr-mdp", 0.2, 3))
    pop = _population(*members)
    z = torch.randn(4, 6, 9, generator=torch.Generator().manual_seed(2))
    j = pop.player_objective(z)
    with torch.no_grad():
        mu, nu = pop.actor_inner(z), pop.adversary_inner(z)
        q = lambda a: critic_forward(pop.critic, z, a)  # noqa: E731
        expected = [
            q(0.7 * mu + 0.3 * nu)[0].mean(),
            (0.6 * q(mu) + 0.4 * q(nu))[1].mean(),
            q(mu)[2].mean(),
            q(0.8 * mu + 0.2 * nu)[3].mean(),
        ]
    assert torch.allclose(j.detach(), torch.stack(expected), atol=1e-6)
    grads = torch.autograd.grad(j.sum(), pop.actor_inner.params + pop.adversary_inner.params)
    assert all(g[2].abs().sum() == 0 for g in grads[len(grads) // 2 :])  # DDPG: no adversary
    for m, member in enumerate(members):
        alone = _population(member)
        (j_alone,) = alone.player_objective(z[m : m + 1])
        mine = torch.autograd.grad(
            j_alone, alone.actor_inner.params + alone.adversary_inner.params, allow_unused=True
        )
        for g, g_alone in zip(grads, mine, strict=True):
            g_alone = torch.zeros_like(g[:1]) if g_alone is None else g_alone  # no adversary
            assert torch.allclose(g[m], g_alone[0], atol=1e-6)


def _transitions(members, rows=300, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(members, rows, 9))
    actions = rng.uniform(-1, 1, (members, rows, 3))
    return obs, actions, rng.normal(size=(members, rows)), obs, np.zeros((members, rows))


def _filled(pop, transitions):
    pop.normalizer.update(transitions[0])
    pop.buffer.add(*transitions)
    return pop


def test_bfloat16_updates_follow_float32_closely_with_float32_weights_and_gradients():
    pop = _population(("ar-ddpg", 0.3, 0), config=CONFIG.replace(hidden=(32, 32, 32)))
    z = torch.randn(1, 64, 9, generator=torch.Generator().manual_seed(1))
    params = pop.actor_inner.params + pop.adversary_inner.params
    (exact,) = pop.player_objective(z)
    exact_grads = torch.autograd.grad(exact, params)
    with hidden_precision(torch.bfloat16):
        (mixed,) = pop.player_objective(z)
        mixed_grads = torch.autograd.grad(mixed, params)
    assert mixed.dtype == torch.float32 and all(g.dtype == torch.float32 for g in mixed_grads)
    gap, scale = abs(float(mixed.detach() - exact.detach())), abs(float(exact.detach()))
    assert 0 < gap < 1e-2 * scale + 1e-3  # bfloat16, but close
    for g, g_exact in zip(mixed_grads, exact_grads, strict=True):
        assert (g - g_exact).norm() <= 0.05 * g_exact.norm() + 1e-6


def test_a_bfloat16_member_updates_as_it_does_alone():
    config = CONFIG.replace(hidden=(32, 32, 32), update_dtype="bfloat16", batch_size=16)
    members = (("ddpg", None, 0), ("ar-ddpg", 0.3, 1), ("pr-mdp", 0.2, 2))
    data = _transitions(len(members))
    crowd = _filled(_population(*members, config=config), data)
    fp32 = _filled(_population(*members, config=config.replace(update_dtype="float32")), data)
    for pop in (crowd, fp32):
        for _ in range(3):
            pop.update(np.ones(len(members), dtype=bool))
    assert crowd.critic.flat.dtype == torch.float32
    assert not torch.equal(crowd.critic.flat, fp32.critic.flat)  # the products were bf16
    for m, member in enumerate(members):
        alone = _filled(_population(member, config=config), [a[m : m + 1] for a in data])
        for _ in range(3):
            alone.update(np.ones(1, dtype=bool))
        for net in ("actor", "adversary", "critic"):
            mine, theirs = getattr(alone, net).flat[0], getattr(crowd, net).flat[m]
            assert torch.allclose(mine, theirs, atol=1e-6), (member, net)


def test_executed_actions_mix_agent_and_adversary():
    pop = _population(("ar-ddpg", 0.3, 0), ("pr-mdp", 0.4, 1))
    obs = np.random.default_rng(0).normal(size=(2, 2000, 9)) * 3
    actions = pop.act(obs, np.zeros((2, 2000), bool), explore=False)
    z = torch.from_numpy(pop.normalizer.normalize(obs))
    with torch.no_grad():
        mu, nu = pop.actor(z).numpy(), pop.adversary(z).numpy()
    assert np.allclose(actions[0], 0.7 * mu[0] + 0.3 * nu[0], atol=1e-6)  # eq D5
    took_adversary = np.isclose(actions[1], nu[1], atol=1e-6).all(axis=1)
    took_agent = np.isclose(actions[1], mu[1], atol=1e-6).all(axis=1)
    assert (took_adversary | took_agent).all()
    assert took_adversary.mean() == pytest.approx(0.4, abs=0.04)  # PR-MDP: ν w.p. α


def test_random_phase_actions_are_uniform_and_bounded():
    pop = _population(("ddpg", None, 0))
    actions = pop.act(np.zeros((1, 4000, 9)), np.ones((1, 4000), bool))
    assert np.abs(actions).max() <= 1.0
    assert actions.std() == pytest.approx(1 / math.sqrt(3), abs=0.03)


def test_fgsm_observations_stay_in_budget_and_lower_q():
    config = CONFIG.replace(adversarial_obs_eps=0.5, adversarial_obs_tries=8)
    pop = _population(("adv-ddpg", None, 0), ("ddpg", None, 1), config=config)
    z = torch.randn(2, 64, 9, generator=torch.Generator().manual_seed(0))
    perturbed = pop.perturb_observations(z)
    assert (perturbed[0] - z[0]).abs().max() <= 0.5 + 1e-6
    assert torch.equal(perturbed[1], z[1])  # ε = 0: untouched
    with torch.no_grad():
        q_clean = critic_forward(pop.critic, z, pop.actor(z))[0]
        q_attacked = critic_forward(pop.critic, z, pop.actor(perturbed))[0]
    assert (q_attacked <= q_clean + 1e-6).all() and (q_attacked < q_clean).any()


def test_compiled_fgsm_observations_are_the_torch_passes():
    """AdvDDPG's acting perturbation is one compiled pass per perturbed member; the torch
    passes inside ``mlp_kernels.disabled()`` are its reference. Members 0 and 2 of three are
    perturbed, from the same random streams in both populations, with actions driven away
    from 0 so that tanh's derivative matters. The gradient's signs and the argmin agree up
    to float32 rounding, so nearly every row is the same candidate."""
    from skyshield import mlp_kernels

    config = CONFIG.replace(adversarial_obs_eps=0.5, adversarial_obs_tries=6)
    specs = (("adv-ddpg", None, 0), ("ddpg", None, 1), ("adv-ddpg", None, 2))
    compiled_pop, torch_pop = _population(*specs, config=config), _population(*specs, config=config)
    with torch.no_grad():  # actions away from 0, where tanh's derivative is not 1
        for pop in (compiled_pop, torch_pop):
            pop.actor.params[-2].mul_(3000.0)
    z = torch.randn(3, 200, 9, generator=torch.Generator().manual_seed(0))
    compiled = compiled_pop.perturb_observations(z)
    with mlp_kernels.disabled():
        reference = torch_pop.perturb_observations(z)
    assert torch.equal(compiled[1], z[1])  # ε = 0: untouched
    same = (compiled[[0, 2]] - reference[[0, 2]]).abs().amax(dim=-1) <= 1e-6
    # 99.5–100% over input seeds (a kernel without tanh's backward: 27%); the rest are
    # rounding in near-ties of the untrained critic's Q values.
    assert same.float().mean() >= 0.98
    assert not torch.equal(compiled[[0, 2]], z[[0, 2]])  # the perturbed members moved


@pytest.mark.parametrize("optimizer", ["adam", "moments", "rmsprop", "lerp"])
def test_a_members_update_does_not_depend_on_the_other_members_masks(optimizer):
    """Members 0 and 1 step every time; member 2 is masked on some steps. Their results must
    be bit for bit those of the run where nobody is masked (what makes a population resumed
    from different moments continue exactly)."""
    from skyshield.agents.stacked import StackedMLP

    def run(masks):
        torch.manual_seed(0)
        params = [torch.randn(3, 7, 5), torch.randn(3, 1, 5)]
        other = [torch.randn(3, 7, 5), torch.randn(3, 1, 5)]
        if optimizer == "adam":
            opt = StackedAdam(params, lr=1e-3)
        elif optimizer != "lerp":
            opt = LangevinSGD(
                params,
                lr=0.01,
                momentum=0.9,
                weight_decay=5e-4,
                psi=torch.tensor([0.1, 0.2, 0.0]),
                preconditioner=optimizer,
            )
        net, target = StackedMLP(params, squash=False), StackedMLP(other, squash=False)
        if optimizer == "lerp":  # the networks hold copies; update and read their own views
            params, other = net.params, target.params
        gen = torch.Generator().manual_seed(1)
        for mask in masks:
            grads = [torch.randn(p.shape, generator=gen) for p in params]
            noise = [torch.randn(p.shape, generator=gen) for p in params]
            if optimizer == "adam":
                opt.step(grads, mask)
            elif optimizer == "lerp":
                weight = torch.full((3,), 0.01) if mask is None else torch.where(mask, 0.01, 0.0)
                target.lerp_(net, weight)
                with torch.no_grad():
                    for p, g in zip(params, grads, strict=True):
                        p.add_(g)
            else:
                opt.step(grads, noise, mask)
        return other if optimizer == "lerp" else params

    partial = torch.tensor([True, True, False])
    alone = run([None] * 6)
    masked = run([None, partial, None, partial, partial, None])
    assert all(torch.equal(a[:2], b[:2]) for a, b in zip(alone, masked, strict=True))
    assert not all(torch.equal(a[2], b[2]) for a, b in zip(alone, masked, strict=True))


def test_the_optimiser_kernels_refuse_tensors_they_cannot_update_in_place():
    w = torch.zeros(2, 6)
    for bad in (w[:, ::2], w.double()):  # a strided view, another dtype
        with pytest.raises(ValueError, match="contiguous float32"):
            StackedAdam([bad], lr=0.01).step([torch.ones_like(bad)])
    # Gradients and noise are only read: a strided gradient is fine (copied).
    opt = StackedAdam([w], lr=0.01)
    opt.step([torch.ones(2, 12)[:, ::2]])
    assert (w < 0).all()


def test_the_optimiser_kernels_are_ready_before_the_first_update():
    """Making the optimisers compiles (or loads) every kernel for the argument types the
    updates pass: a population's first update compiles nothing more."""
    from skyshield.agents import optim_kernels as kernels

    kernel_list = (kernels.adam_step, kernels.sgld_moments_step, kernels.sgld_rmsprop_step)
    for preconditioner in ("moments", "rmsprop"):
        config = CONFIG.replace(preconditioner=preconditioner)
        pop = _population(("ddpg", 0.0, 0), ("ar-ddpg", 0.2, 0), ("ar-ddpg", 0.4, 1), config=config)
        alone = _population(("ar-ddpg", 0.2, 0), config=config)  # P = 1: a C-layout noise row
        before = [len(k.signatures) for k in kernel_list]
        assert all(before)
        for p in (pop, alone):
            obs = np.random.default_rng(0).normal(size=(p.members, 64, 9))
            p.buffer.add(obs, np.zeros((p.members, 64, 3)), np.zeros((p.members, 64)), obs,
                         np.zeros((p.members, 64)))  # fmt: skip
            p.normalizer.update(obs)
            p.update(np.ones(p.members, dtype=bool))
            p.update(np.array([True] + [False] * (p.members - 1)))
        assert [len(k.signatures) for k in kernel_list] == before
