"""The compiled small-batch passes (skyshield.mlp_kernels) against the torch passes they replace."""

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info

from skyshield import mlp_kernels
from skyshield.agents.algorithms import make_spec
from skyshield.agents.population import Population
from skyshield.attacks import FrankWolfeAttack, PerRowTargets, PGDAttack, actor_loss_gradient
from skyshield.config import PRESETS
from skyshield.meta import build_meta_policy
from skyshield.meta.shift import StackedValues
from skyshield.testing import agents_from_population


@pytest.fixture(scope="module")
def arms():
    """A DDPG reference and three AR-DDPG members with distinct weights (3 × 32 hidden)."""
    config = PRESETS["smoke"].replace(hidden=(32, 32, 32))
    specs = [make_spec("ddpg", 0), *(make_spec("ar-ddpg", 0, a) for a in (0.1, 0.3, 0.5))]
    agents = agents_from_population(Population(specs, config))
    with torch.no_grad():  # away from the initialisation: larger gradients, live ReLUs
        for k, agent in enumerate(agents):
            for p in (*agent.actor.parameters(), *agent.critic.parameters()):
                p.add_(0.2 * torch.randn(p.shape, generator=torch.Generator().manual_seed(k)))
    return agents


def _states(rows, seed=0):
    return np.random.default_rng(seed).normal(size=(rows, 9)) * 2.0


def _close(fast, slow):
    scale = float(np.abs(slow).max())
    assert scale > 0
    np.testing.assert_allclose(fast, slow, rtol=0, atol=2e-5 * scale)


@pytest.fixture
def one_thread():
    """torch on one thread, as in every SkyShield job: every batch size takes the kernels."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def kernel_calls(monkeypatch):
    """How often the compiled gradient, attack iterations and values ran."""
    calls = {
        "actor_loss_gradient": 0,
        "sign_gradient_steps": 0,
        "values": 0,
        "self_induced_values": 0,
    }

    def counting(name):
        run = getattr(mlp_kernels, name)

        def counted(*args):
            calls[name] += 1
            return run(*args)

        return counted

    for name in calls:
        monkeypatch.setattr(mlp_kernels, name, counting(name))
    return calls


@pytest.mark.parametrize("rows", [1, 7, 32, 600])
def test_the_compiled_gradient_equals_the_torch_chain(arms, rows, one_thread, kernel_calls):
    agent = arms[0]
    z = agent.normalize(torch.from_numpy(_states(rows)).float())
    delta = 0.3 * torch.randn(z.shape, generator=torch.Generator().manual_seed(rows))
    fast = actor_loss_gradient(agent, z, delta)
    with mlp_kernels.disabled():
        slow = actor_loss_gradient(agent, z, delta)
    assert kernel_calls["actor_loss_gradient"] == 1  # the first call only
    _close(fast.numpy(), slow.numpy())


def test_the_compiled_gradient_serves_rows_of_several_targets(arms, kernel_calls):
    """A switching policy's rows, each through its own member (the padded stacked layout)."""
    targets = PerRowTargets(arms)
    index = np.random.default_rng(1).integers(len(arms), size=90)
    view = targets.select(index)
    z = view.normalize(torch.from_numpy(_states(90)).float())
    delta = 0.3 * torch.randn(z.shape, generator=torch.Generator().manual_seed(2))
    fast = actor_loss_gradient(view, z, delta)
    with mlp_kernels.disabled():
        slow = actor_loss_gradient(view, z, delta)
    assert kernel_calls["actor_loss_gradient"] == 1
    _close(fast.numpy(), slow.numpy())


@pytest.mark.parametrize("rows", [1, 32, 90])
@pytest.mark.parametrize(
    ("momentum", "bound"), [(0.0, np.inf), (0.6, np.inf), (0.0, 0.4), (0.3, 0.2)]
)
def test_an_attacks_iterations_in_one_call_are_its_numpy_loop(
    arms, rows, momentum, bound, kernel_calls
):
    """Frank–Wolfe's and PGD's iterations as one compiled call: bit for bit the NumPy loop
    over the same compiled gradients (one target, and a switching policy's rows)."""
    from skyshield.attacks.gradient import gradient_function, sign_gradient_steps

    rng = np.random.default_rng(rows)
    targets = [arms[0], PerRowTargets(arms).select(rng.integers(len(arms), size=rows))]
    keep, move = rng.uniform(0.5, 1.0, 12), rng.uniform(0.0, 0.3, 12)
    for target in targets:
        z = target.normalize(torch.from_numpy(_states(rows, seed=rows)).float())
        start = torch.rand(z.shape, generator=torch.Generator().manual_seed(3)) - 0.5
        gradient = gradient_function(target, z)
        fused, looped = start.clone(), start.clone()
        sign_gradient_steps(gradient, fused, keep, move, momentum, bound)
        assert kernel_calls["sign_gradient_steps"] == 1 and kernel_calls["actor_loss_gradient"] == 0
        sign_gradient_steps(lambda d, g=gradient: g(d), looped, keep, move, momentum, bound)
        assert kernel_calls["actor_loss_gradient"] == 12
        assert torch.equal(fused, looped) and not torch.equal(fused, start)
        assert float(fused.abs().max()) <= np.float32(bound)
        kernel_calls.update(sign_gradient_steps=0, actor_loss_gradient=0)


def test_the_compiled_values_equal_the_torch_pass(arms, kernel_calls):
    slots = [arms[0], arms[0], *arms[1:]]
    stacked = StackedValues.build(slots, [False, False, True, True, True])
    assert stacked is not None
    obs = np.stack([_states(32, seed) for seed in range(len(slots))])
    fast = stacked(obs)
    with mlp_kernels.disabled():
        slow = stacked(obs)
    assert kernel_calls["values"] == 1
    _close(fast, slow)


@pytest.mark.parametrize("rows", [1, 7, 32, 90])
@pytest.mark.parametrize(("eps", "steps", "momentum"), [(1.0, 10, 0.0), (0.3, 4, 0.5)])
def test_the_self_induced_shift_in_one_call_is_its_composition(
    arms, rows, eps, steps, momentum, kernel_calls
):
    """The online decision's attack and values as one compiled call: bit for bit Frank–Wolfe's
    perturb followed by the stacked values (states far out, so that the clip bites too)."""
    from skyshield.meta.shift import SelfInducedValues, attacked_values

    states = _states(rows, seed=rows) * np.where(np.arange(9) % 3 == 0, 40.0, 1.0)
    shift = SelfInducedValues(arms[0], arms[1:])
    assert shift.networks is not None

    def attack():
        return FrankWolfeAttack(eps, steps=steps, momentum=momentum, seed=rows)

    clean, attacked = shift(states, attack())
    assert kernel_calls["self_induced_values"] == 1 and kernel_calls["sign_gradient_steps"] == 0
    adv = attack().perturb(states, arms[0])
    clean_2, attacked_2 = attacked_values(arms[0], arms[1:], states, adv, shift.stacked)
    assert kernel_calls["sign_gradient_steps"] == 1 and kernel_calls["values"] == 1
    assert clean.dtype == attacked.dtype == np.float64 and attacked.shape == (len(arms), rows)
    np.testing.assert_array_equal(clean, clean_2)
    np.testing.assert_array_equal(attacked, attacked_2)
    assert not np.array_equal(attacked[0], clean)  # the attack moved the reference's values
    with mlp_kernels.disabled():  # the torch passes, to float rounding
        clean_3, attacked_3 = shift(states, attack())
    assert kernel_calls["self_induced_values"] == 1
    _close(clean, clean_3)
    _close(attacked, attacked_3)


def test_the_self_induced_shift_falls_back_where_it_cannot_fuse(arms, kernel_calls):
    """Another attack, or arms that do not stack, take the composition itself."""
    from skyshield.meta.shift import SelfInducedValues, attacked_values

    states = _states(16, seed=2)
    shift = SelfInducedValues(arms[0], arms[1:])
    pgd = PGDAttack(0.5, steps=3, seed=1)
    clean, attacked = shift(states, pgd)
    adv = PGDAttack(0.5, steps=3, seed=1).perturb(states, arms[0])
    expected = attacked_values(arms[0], arms[1:], states, adv, shift.stacked)
    np.testing.assert_array_equal(clean, expected[0])
    np.testing.assert_array_equal(attacked, expected[1])
    apart = SelfInducedValues(arms[0], arms[1:], stack=False)
    assert apart.stacked is None and apart.networks is None
    clean, attacked = apart(states, FrankWolfeAttack(0.5, steps=3, seed=1))
    adv = FrankWolfeAttack(0.5, steps=3, seed=1).perturb(states, arms[0])
    expected = attacked_values(arms[0], arms[1:], states, adv)
    np.testing.assert_array_equal(clean, expected[0])
    np.testing.assert_array_equal(attacked, expected[1])
    assert kernel_calls["self_induced_values"] == 0


def test_attacks_through_the_kernels_keep_their_result(arms):
    """PGD and Frank–Wolfe take signs of the gradient: over 64 states of a trained-like agent
    the compiled pass changes none of them."""
    states = _states(64, seed=3)
    for attack in (PGDAttack(1.0, steps=20, seed=4), FrankWolfeAttack(1.0, seed=4)):
        fast = attack.perturb(states, arms[1])
        attack.torch_rng.manual_seed(4)
        with mlp_kernels.disabled():
            slow = attack.perturb(states, arms[1])
        np.testing.assert_array_equal(fast, slow)


def test_the_online_meta_policy_takes_the_same_decisions(arms, kernel_calls):
    """P5 asks for today's posterior decisions: 300 decisions with the kernels and with the
    torch passes pick the same arms."""

    def decisions(kernels: bool):
        meta = build_meta_policy(
            arms[0], arms[1:], mode="online", switch_every=1, window=32, fw_steps=10, eps=1.0
        )
        meta.reset(2)
        rng = np.random.default_rng(5)
        if kernels:
            for _ in range(150):
                meta.predict(rng.normal(size=(2, 9)) * 2.0)
        else:
            with mlp_kernels.disabled():
                for _ in range(150):
                    meta.predict(rng.normal(size=(2, 9)) * 2.0)
        return [(e.tolist(), a.tolist()) for e, _, a in meta.decisions]

    fast = decisions(True)
    assert kernel_calls["self_induced_values"] > 0
    slow = decisions(False)
    assert len(fast) == 150 and fast == slow
    assert len({arm for _, chosen in fast for arm in chosen}) > 1  # the posterior moved


def _blas_threads():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_one_blas_thread_is_scoped_and_reentrant():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=2, user_api="blas"):
        before = _blas_threads()
        with mlp_kernels.one_blas_thread:
            with mlp_kernels.one_blas_thread:
                assert set(_blas_threads()) == {1}
            assert set(_blas_threads()) == {1}  # still inside the outer block
        assert _blas_threads() == before


def test_which_batches_take_the_kernels():
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert mlp_kernels.applies(mlp_kernels.MAX_ROWS)
        assert not mlp_kernels.applies(mlp_kernels.MAX_ROWS + 1)  # torch's threads share it
        torch.set_num_threads(1)
        assert mlp_kernels.applies(10 * mlp_kernels.MAX_ROWS)
        with mlp_kernels.disabled():
            assert not mlp_kernels.applies(1)
        assert mlp_kernels.applies(1)
    finally:
        torch.set_num_threads(threads)


def test_per_row_targets_follow_weights_updated_in_place(arms):
    """The stacked weights cached on a PerRowTargets (shared by its views) are rebuilt when a
    target's weights change in place."""
    import copy

    from skyshield.attacks.gradient import _autograd_gradient

    targets = PerRowTargets([copy.deepcopy(a) for a in arms])
    index = np.arange(40) % len(arms)
    z = targets.select(index).normalize(torch.from_numpy(_states(40, seed=6)).float())
    delta = 0.3 * torch.randn(z.shape, generator=torch.Generator().manual_seed(7))
    before = actor_loss_gradient(targets.select(index), z, delta)
    with torch.no_grad():
        for p in targets.targets[2].critic.parameters():
            p.mul_(1.5)
    after = actor_loss_gradient(targets.select(index), z, delta)
    changed = torch.from_numpy(index == 2)
    assert torch.equal(before[~changed], after[~changed])
    expected = _autograd_gradient(targets.targets[2], z[changed], delta[changed])
    _close(after[changed].numpy(), expected.numpy())
