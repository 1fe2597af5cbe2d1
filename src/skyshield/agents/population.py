"""The shared off-policy learner, for a population of agents trained as one batch.

Each member has an agent μ_θ, an adversary ν_ω (unused by DDPG and AdvDDPG), one critic Q_φ
shared by both players, target copies of all three, an observation normaliser, a replay buffer
and its own random generators. Algorithms differ only in the switches of
:mod:`skyshield.agents.algorithms`; the update below is the same code for all of them.

One update phase of Algorithm 1 (``update``), for every member at once:

1. ``θ^(1) ← θ_t``, ``ω^(1) ← ω_t`` (inner iterates start from the outer parameters);
2. for ``k = 1 … K_t``: sample a minibatch; critic target (eq D6, or PR-MDP's expectation);
   critic Adam step on eq D7; agent and adversary gradients (eq D8) and SGLD steps
   (eqs D4, D9, D10); averaging ``θ̄ ← (1−β)θ̄ + βθ^(k+1)`` (eq D11); soft targets (eq D13);
3. ``θ_{t+1} ← (1−β)θ_t + βθ̄`` (eq D12). Rollouts act with the outer ``θ_t``.

A constrained population (``TrainConfig.constraint``) also learns a cost critic ``Q_c`` per
member, by the same target rule with the step costs in place of the rewards, and its players
ascend (the agent) and descend (the adversary) the Lagrangian ``(J − λ J_c) / (1 + λ)``, ``J_c``
the player objective on ``Q_c`` and ``λ`` the member's multiplier
(:mod:`skyshield.agents.lagrange`; the normalisation by ``1 + λ`` is OmniSafe's and keeps the
step size as λ grows). Every member kind trains this way unchanged otherwise.

With β = 1 (every algorithm but AR-DDPG) the three copies coincide and the phase is plain
DDPG-style training. Eq D13 is printed with τ on the target side; with τ = 0.01 that would
copy the online nets at every step, so the usual Polyak form ``(1−τ)·target + τ·online`` is
used, τ = 0.01 the *soft* rate (docs/agents.md).

The gradients of a float32 update come from the compiled kernels of
:mod:`skyshield.agents.update_kernels` (two compiled passes per step, each member by itself;
figures in benchmarks/RESULTS.md); the torch passes below are their reference
(:func:`skyshield.mlp_kernels.disabled`) and compute bfloat16 updates.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from skyshield import mlp_kernels
from skyshield.agents import update_kernels
from skyshield.agents.algorithms import MemberSpec
from skyshield.agents.buffer import ReplayBuffer
from skyshield.agents.checkpoint import expect_shape
from skyshield.agents.lagrange import LagrangeMultiplier
from skyshield.agents.normalizer import RunningNormalizer, standardize
from skyshield.agents.stacked import (
    LangevinSGD,
    StackedAdam,
    StackedMLP,
    critic_forward,
    hidden_precision,
    split,
)
from skyshield.config import TrainConfig
from skyshield.envs.simulator import ACT_DIM, OBS_DIM
from skyshield.errors import CheckpointError

Tensor = torch.Tensor
#: Scale of the actors' final layer at initialisation (Lillicrap et al. 2016).
ACTOR_FINAL_SCALE = 3e-3


def member_seed_sequence(seed: int, *purpose: int) -> np.random.SeedSequence:
    """The seed sequence of one random stream of a member (purpose codes below)."""
    return np.random.SeedSequence([int(seed), *purpose])


# Purpose codes of the member streams: every random choice flows from the member's seed.
STREAM_INIT, STREAM_ACT, STREAM_SAMPLE, STREAM_LANGEVIN, STREAM_ENV, STREAM_EVAL = range(6)
STREAM_COST_INIT = 6  # a constrained member's cost critic


def member_subset(flags: Tensor) -> Tensor | None:
    """Indices of the members where ``flags`` (``(P,)`` bool), or None when that is every
    member, so that work for all of them needs no indexing."""
    return None if bool(flags.all()) else torch.nonzero(flags)[:, 0]


def take(t: Tensor, members: Tensor | None) -> Tensor:
    """The rows of ``members`` of a per-member tensor (all of it for None)."""
    return t if members is None else t[members]


def torch_generator(seed: int, purpose: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed(int(member_seed_sequence(seed, purpose).generate_state(1, np.uint64)[0] >> 1))
    return g


def replay_capacity(config: TrainConfig) -> int:
    """Replay slots to allocate per member: ``buffer_size``, or fewer if training cannot
    fill them (``(episodes + num_envs) × max_steps`` transitions at most), so the paper's
    1e6-transition buffer costs what its 200 episodes can store. Sampling is unchanged: a
    buffer that never wraps holds the same transitions whatever its capacity."""
    from skyshield.envs.scenarios import get_scenario

    most = (config.episodes + config.num_envs) * get_scenario(config.scenario).max_steps
    return int(min(config.buffer_size, most))


def memory_estimate(config: TrainConfig, members: int) -> int:
    """Bytes a population of ``members`` needs: replay buffers, plus every copy of the
    networks (online, target, averaged, optimiser states) at float32."""
    transition = 2 * OBS_DIM + ACT_DIM + 2
    buffers = members * replay_capacity(config) * transition * 4

    def params(inputs: int, outputs: int) -> int:
        widths = [inputs, *config.hidden, outputs]
        return sum((a + 1) * b for a, b in itertools.pairwise(widths))

    players = 2 * params(OBS_DIM, ACT_DIM) * 7  # online, target, inner, mean, 3 optimiser
    critic = params(OBS_DIM + ACT_DIM, 1) * 5  # online, target, Adam moments, gradient
    if config.constraint != "none":  # the cost critic and the buffer's costs
        widths = [OBS_DIM + ACT_DIM, *(config.cost_hidden or config.hidden), 1]
        critic += 5 * sum((a + 1) * b for a, b in itertools.pairwise(widths))
        buffers += members * replay_capacity(config) * 4
    return buffers + members * (players + critic) * 4


class Population:
    """``P`` agents (one :class:`MemberSpec` each) sharing one :class:`TrainConfig`.

    Attributes:
        actor, adversary, critic: outer parameters (the ones that act and are saved).
        actor_inner, adversary_inner: SGD iterates θ^k, ω^k (aliases of the outer nets when
            no member averages, i.e. β = 1 for all).
        actor_mean, adversary_mean: averaged θ̄, ω̄ (eq D11).
        actor_target, adversary_target, critic_target: target networks (eq D13).
        normalizer: per-member observation statistics.
        buffer: per-member replay.
        cost_critic, cost_critic_target, multiplier: a constrained population's cost
            critics ``Q_c``, their targets, and the members' Lagrange multipliers (None
            without a constraint).
    """

    def __init__(self, specs: Sequence[MemberSpec], config: TrainConfig) -> None:
        if not specs:
            raise ValueError("a population needs at least one member")
        self.specs = list(specs)
        self.config = config
        p = self.members = len(self.specs)
        hidden = config.hidden
        init = [torch_generator(s.seed, STREAM_INIT) for s in self.specs]
        self.actor = StackedMLP.init(init, OBS_DIM, ACT_DIM, hidden, True, ACTOR_FINAL_SCALE)
        self.adversary = StackedMLP.init(init, OBS_DIM, ACT_DIM, hidden, True, ACTOR_FINAL_SCALE)
        self.critic = StackedMLP.init(init, OBS_DIM + ACT_DIM, 1, hidden, False)
        self.critic.requires_grad_()
        self.critic_target = self.critic.clone()
        self.actor_target, self.adversary_target = self.actor.clone(), self.adversary.clone()
        self.constrained = config.constraint != "none"
        self.cost_critic: StackedMLP | None = None
        self.cost_critic_target: StackedMLP | None = None
        self.multiplier: LagrangeMultiplier | None = None
        if self.constrained:
            cost_init = [torch_generator(s.seed, STREAM_COST_INIT) for s in self.specs]
            self.cost_critic = StackedMLP.init(
                cost_init, OBS_DIM + ACT_DIM, 1, config.cost_hidden or hidden, False
            )
            self.cost_critic.requires_grad_()
            self.cost_critic_target = self.cost_critic.clone()
            self.multiplier = LagrangeMultiplier.from_config(p, config)

        info = [s.info for s in self.specs]
        self.alpha = torch.tensor([s.alpha for s in self.specs], dtype=torch.float32)
        self.probabilistic = torch.tensor([i.probabilistic for i in info])
        langevin = torch.tensor([i.langevin for i in info])
        psi = self.psi = torch.where(langevin, config.langevin_noise, 0.0)
        self.beta = torch.where(langevin, config.averaging, 1.0)
        self.averages = bool((self.beta < 1.0).any())
        self.adversary_every = torch.tensor(
            [config.adversary_every if i.periodic_adversary else 1 for i in info]
        )
        self.has_adversary = self.alpha > 0
        self.obs_eps = torch.tensor(
            [config.adversarial_obs_eps if i.adversarial_observations else 0.0 for i in info]
        )
        self.any_probabilistic = bool(self.probabilistic.any())
        self.any_adversarial_obs = bool((self.obs_eps > 0).any())
        self.any_adversary = bool(self.has_adversary.any())
        #: The hidden layers' arithmetic in updates (None: float32; see ``update_dtype``).
        self.hidden_dtype = None if config.update_dtype == "float32" else torch.bfloat16
        if self.hidden_dtype is None:
            update_kernels.load(parallel=update_kernels.threads(p) > 1)
        # Work only some members need (an adversary, PR-MDP's two critic values, AdvDDPG's
        # perturbed observations) is done for those members alone (None: every member).
        self.adversary_members = member_subset(self.has_adversary)
        self.perturbed_members = member_subset(self.obs_eps > 0)
        self.mixed_members = member_subset(~self.probabilistic)
        self.probabilistic_members = member_subset(self.probabilistic)
        #: Member order of the rows ``cat([mixed, probabilistic])`` (see :meth:`by_kind`).
        self._kind_order = torch.argsort(
            torch.cat(
                [torch.nonzero(~self.probabilistic)[:, 0], torch.nonzero(self.probabilistic)[:, 0]]
            )
        )

        if self.averages:
            self.actor_inner, self.adversary_inner = self.actor.clone(), self.adversary.clone()
            self.actor_mean, self.adversary_mean = self.actor.clone(), self.adversary.clone()
        else:
            self.actor_inner, self.adversary_inner = self.actor, self.adversary
            self.actor_mean, self.adversary_mean = self.actor, self.adversary
        self.actor_inner.requires_grad_()
        self.adversary_inner.requires_grad_()

        # The optimisers see each network as its one (P, total) tensor (StackedMLP.flat).
        self.critic_opt = StackedAdam([self.critic.flat], config.critic_lr)
        self.cost_critic_opt = (
            StackedAdam([self.cost_critic.flat], config.critic_lr)
            if self.cost_critic is not None
            else None
        )
        kwargs: dict[str, Any] = dict(
            lr=config.player_lr,
            momentum=config.player_momentum,
            weight_decay=config.weight_decay,
            psi=psi,
            preconditioner=config.preconditioner,
            decay=config.preconditioner_decay,
        )
        self.actor_opt = LangevinSGD([self.actor_inner.flat], **kwargs)
        self.adversary_opt = LangevinSGD([self.adversary_inner.flat], **kwargs)
        self.noise_generators = [torch_generator(s.seed, STREAM_LANGEVIN) for s in self.specs]
        self.noisy = self.actor_opt.noisy
        self._noise_rows: dict[tuple[int, ...], tuple[Tensor, list[Tensor], bool]] = {}

        self.normalizer = RunningNormalizer(OBS_DIM, members=p)
        self.buffer = ReplayBuffer(
            replay_capacity(config), OBS_DIM, ACT_DIM, members=p, costs=self.constrained
        )
        self.act_rngs = [
            np.random.default_rng(member_seed_sequence(s.seed, STREAM_ACT)) for s in self.specs
        ]
        self.sample_rngs = [
            np.random.default_rng(member_seed_sequence(s.seed, STREAM_SAMPLE)) for s in self.specs
        ]
        self.updates = np.zeros(p, dtype=np.int64)  # update phases done per member
        self.gradient_steps = np.zeros(p, dtype=np.int64)
        self.last_losses = {"critic": np.zeros(p), "actor": np.zeros(p)}
        if self.constrained:
            self.last_losses["cost_critic"] = np.zeros(p)
        self._kernel_state: _KernelState | None = None

    # ------------------------------------------------------------- member state
    def networks(self) -> dict[str, StackedMLP]:
        """Every stacked network by its checkpoint name (the averaging copies only when a
        member averages)."""
        nets = {
            "actor": self.actor,
            "adversary": self.adversary,
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor_target": self.actor_target,
            "adversary_target": self.adversary_target,
        }
        if self.cost_critic is not None and self.cost_critic_target is not None:
            nets["cost_critic"] = self.cost_critic
            nets["cost_critic_target"] = self.cost_critic_target
        if self.averages:
            nets.update(
                {
                    "actor_inner": self.actor_inner,
                    "adversary_inner": self.adversary_inner,
                    "actor_mean": self.actor_mean,
                    "adversary_mean": self.adversary_mean,
                }
            )
        return nets

    def optimizer_tensors(self) -> dict[str, Tensor]:
        """Every optimiser's stacked state tensors by checkpoint name, one per layer tensor
        (``exp_avg.0`` shaped like the first weight, …): views of the optimisers' flat state."""
        out = {}
        optimisers: list[tuple[str, Any, StackedMLP]] = [
            ("critic_opt", self.critic_opt, self.critic),
            ("actor_opt", self.actor_opt, self.actor),
            ("adversary_opt", self.adversary_opt, self.adversary),
        ]
        if self.cost_critic_opt is not None and self.cost_critic is not None:
            optimisers.append(("cost_critic_opt", self.cost_critic_opt, self.cost_critic))
        for name, opt, net in optimisers:
            for key, value in opt.state_tensors().items():
                if key == "steps":
                    out[f"{name}.{key}"] = value
                    continue
                field = key.rsplit(".", 1)[0]
                for i, view in enumerate(split(value, net.shapes)):
                    out[f"{name}.{field}.{i}"] = view
        return out

    def member_state(self, m: int) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Member ``m``'s state: its tensors (networks, optimiser moments, replay buffer) and
        its JSON part (normaliser, random generators, update counters, and a constrained
        member's multiplier)."""
        tensors: dict[str, Tensor] = {}
        for name, net in self.networks().items():
            for i, param in enumerate(net.params):
                tensors[f"{name}.{i}"] = param.detach()[m]
        for name, value in self.optimizer_tensors().items():
            tensors[name] = value[m]
        for name, array in self.buffer.member_state(m).items():
            tensors[f"buffer.{name}"] = torch.from_numpy(np.ascontiguousarray(array))
        tensors["rng.noise"] = self.noise_generators[m].get_state()
        meta = {
            "counters": {
                "updates": int(self.updates[m]),
                "gradient_steps": int(self.gradient_steps[m]),
            },
            "normalizer": {k: v[m].tolist() for k, v in self.normalizer.state_dict().items()},
            "rngs": {
                "act": self.act_rngs[m].bit_generator.state,
                "sample": self.sample_rngs[m].bit_generator.state,
            },
        }
        if self.multiplier is not None:
            meta["multiplier"] = self.multiplier.state(m)
        return tensors, meta

    def load_member_state(
        self, m: int, tensors: Mapping[str, Tensor], meta: Mapping[str, Any], where: str
    ) -> None:
        """Restore member ``m`` from :meth:`member_state` (CheckpointError if inconsistent).

        A checkpoint without averaging copies restores them from the outer networks. One
        written while the SGLD noise came from a NumPy generator (it has no ``rng.noise``
        tensor) resumes a member without noise (ψ = 0) and is refused, with a clear error, for
        a member with noise.
        """
        try:
            with torch.no_grad():
                for name, net in self.networks().items():
                    for i, param in enumerate(net.params):
                        key = (
                            f"{name}.{i}"
                            if f"{name}.{i}" in tensors
                            else f"{name.split('_')[0]}.{i}"
                        )
                        param[m] = expect_shape(tensors, key, tuple(param.shape[1:]), where)
                for name, value in self.optimizer_tensors().items():
                    value[m] = expect_shape(tensors, name, tuple(value.shape[1:]), where)
            fields = [*self.buffer.fields, *(["position"] if "buffer.position" in tensors else [])]
            self.buffer.load_member_state(m, {f: tensors[f"buffer.{f}"].numpy() for f in fields})
            if self.multiplier is not None:
                self.multiplier.load(m, meta["multiplier"], where)
            counters = meta["counters"]
            self.updates[m] = counters["updates"]
            self.gradient_steps[m] = counters["gradient_steps"]
            norm = self.normalizer.state_dict()
            for key in norm:
                norm[key][m] = np.asarray(meta["normalizer"][key], dtype=float)
            self.normalizer.load_state_dict(norm)
            rngs = meta["rngs"]
            self.act_rngs[m].bit_generator.state = rngs["act"]
            self.sample_rngs[m].bit_generator.state = rngs["sample"]
            if "rng.noise" in tensors:
                self.noise_generators[m].set_state(tensors["rng.noise"].contiguous())
            elif self.psi[m] > 0:
                raise CheckpointError(
                    f"{where} was written by an older SkyShield whose SGLD noise came from "
                    "another generator; resume it with that version or train again"
                )
        except CheckpointError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{where} is inconsistent ({exc})") from None

    # ------------------------------------------------------------------ acting
    def act(self, obs: np.ndarray, random_phase: np.ndarray, explore: bool = True) -> np.ndarray:
        """Executed actions ``(P, E, 3)`` for raw observations ``(P, E, 9)``.

        Envs where ``random_phase`` (``(P, E)``: exploration episodes) mix uniform random
        actions of both players; the others act with ``μ + ζ`` and ``ν + ζ'``, ζ ~ N(noise_mean,
        noise_std), mixed by eq D5 (or, PR-MDP, the adversary's with probability α).
        AdvDDPG members act on FGSM-perturbed observations.
        """
        p, e = obs.shape[:2]
        config = self.config
        z = torch.from_numpy(self.normalizer.normalize(obs))
        z_agent = self.perturb_observations(z) if self.any_adversarial_obs else z
        with torch.no_grad():
            mu_t = self.actor(z_agent)
            # Every member's ν at once: with one row per env, indexing the members with an
            # adversary would cost more than it saves (α = 0 never mixes ν in).
            nu_t = self.adversary(z) if self.any_adversary else torch.zeros_like(mu_t)
        mu, nu = mu_t.numpy().astype(np.float64), nu_t.numpy().astype(np.float64)
        out = np.empty((p, e, ACT_DIM))
        alpha = self.alpha.numpy().astype(np.float64)
        random_phase = np.broadcast_to(np.asarray(random_phase, dtype=bool), (p, e))
        for m, rng in enumerate(self.act_rngs):
            if explore:
                agent = mu[m] + rng.normal(config.noise_mean, config.noise_std, (e, ACT_DIM))
                adversary = nu[m] + rng.normal(config.noise_mean, config.noise_std, (e, ACT_DIM))
            else:
                agent, adversary = mu[m], nu[m]
            if random_phase[m].any():
                rand = random_phase[m][:, None]
                agent = np.where(rand, rng.uniform(-1.0, 1.0, (e, ACT_DIM)), agent)
                adversary = np.where(rand, rng.uniform(-1.0, 1.0, (e, ACT_DIM)), adversary)
            if self.probabilistic[m]:
                take = rng.random(e) < alpha[m]
                out[m] = np.where(take[:, None], adversary, agent)
            else:
                out[m] = (1.0 - alpha[m]) * agent + alpha[m] * adversary
        return np.clip(out, -1.0, 1.0)

    def perturb_observations(self, z: Tensor) -> Tensor:
        """AdvDDPG's FGSM observations (Pattanaik et al. 2018) for members with ε > 0.

        Direction ``−sign ∇_z Q(s, μ(z))`` (the state in the critic is the true one);
        ``adversarial_obs_tries`` step sizes drawn in (0, ε]; the candidate with the lowest
        ``Q(s, μ(s + δ))`` is kept, and the clean observation if none lowers Q. Members with
        ε = 0 get ``z`` back; they compute nothing and draw nothing from their streams.

        One compiled pass per perturbed member
        (:func:`skyshield.agents.update_kernels.fgsm_observations`); the torch passes below
        are its reference (:func:`skyshield.mlp_kernels.disabled`).
        """
        config = self.config
        members = self.perturbed_members
        e = z.shape[1]
        tries = config.adversarial_obs_tries
        rngs = self.act_rngs if members is None else [self.act_rngs[m] for m in members.tolist()]
        sizes = torch.from_numpy(
            np.stack([1.0 - rng.random((tries, e)) for rng in rngs])
        ).float()  # (k, T, E) in (0,1]
        k = len(rngs)
        eps = take(self.obs_eps, members).view(-1, 1, 1)
        sizes = torch.cat([torch.zeros(k, 1, e), sizes * eps], dim=1)
        if mlp_kernels.enabled():
            state = self._kernels()
            chosen = update_kernels.fgsm_observations(
                state.critic, state.acting_actor, state.actor_widths, state.critic_widths,
                np.ascontiguousarray(z.numpy(), dtype=np.float32), state.perturbed,
                sizes.numpy(),
            )  # fmt: skip
            return torch.from_numpy(chosen)
        actor, critic = self.actor.select(members), self.critic.select(members)
        zm = take(z, members)
        x = zm.detach().clone().requires_grad_(True)
        q = critic_forward(critic, zm, actor(x))
        (grad,) = torch.autograd.grad(q.sum(), x)
        with torch.no_grad():
            candidates = zm[:, None] - sizes[..., None] * grad.sign()[:, None]  # (k, T+1, E, 9)
            flat = candidates.reshape(k, (tries + 1) * e, -1)
            z_tries = zm[:, None].expand(-1, tries + 1, -1, -1).reshape(k, (tries + 1) * e, -1)
            q_try = critic_forward(critic, z_tries, actor(flat)).reshape(k, tries + 1, e)
            best = q_try.argmin(dim=1)  # (k, E); ties keep the clean observation
            index = best[:, None, :, None].expand(-1, 1, -1, z.shape[-1])
            chosen = torch.gather(candidates, 1, index)[:, 0]
        return chosen if members is None else z.index_copy(0, members, chosen)

    def adversary_actions(self, adversary: StackedMLP, z: Tensor) -> Tensor:
        """``ν(z)`` for the members with an adversary (α > 0), zeros for the others, whose
        α = 0 never mixes it in (``adversary`` is one of the adversary's stacked copies)."""
        members = self.adversary_members
        if members is None:
            return adversary(z)
        nu = z.new_zeros(*z.shape[:-1], ACT_DIM)
        if members.numel() == 0:
            return nu
        return nu.index_copy(0, members, adversary.select(members)(z[members]))

    def by_kind(
        self,
        mixed: Callable[[Tensor | None], Tensor],
        probabilistic: Callable[[Tensor | None], Tensor],
    ) -> Tensor:
        """Per-member rows ``(P, …)``: ``mixed(members)`` for the members that mix the
        players' actions (eq D5), ``probabilistic(members)`` for the PR-MDP ones, each
        called with its members' indices (None: every member) and computed for them alone."""
        if not self.any_probabilistic:
            return mixed(None)
        if self.probabilistic_members is None:
            return probabilistic(None)
        rows = torch.cat([mixed(self.mixed_members), probabilistic(self.probabilistic_members)])
        return rows[self._kind_order]

    # ----------------------------------------------------------------- learning
    def _noise(self, like: Sequence[Tensor], mask: Tensor | None) -> list[Tensor] | None:
        """Standard normal draws shaped like the ``(P, n)`` tensors ``like``, member p's from
        its own generator (only noisy members in ``mask`` draw, so a member's stream never
        depends on the others). A member draws one row of a ``(P, Σn)`` tensor; each network's
        column block of it is copied into a contiguous ``(P, n)`` tensor (views where the
        blocks are contiguous: one network, or one member). All are kept across
        steps: the rows of members without noise stay zero, and those of inactive members,
        which the optimisers skip, keep their last draw.

        The blocks are contiguous for the SGLD kernels (see ``stacked._input``), and kept
        so that no step allocates them."""
        if not self.noisy:
            return None
        sizes = [t.shape[1] for t in like]
        rows = self._noise_rows.get(tuple(sizes))
        if rows is None:  # once: a fresh one per step cost 5% of the 27 agents' update (7 MB)
            flat = torch.zeros(self.members, sum(sizes))
            views = list(flat.split(sizes, dim=1))
            copied = not all(v.is_contiguous() for v in views)
            blocks = [torch.zeros(self.members, n) for n in sizes] if copied else views
            rows = self._noise_rows[tuple(sizes)] = (flat, blocks, copied)
        flat, blocks, copied = rows
        for m, generator in enumerate(self.noise_generators):
            if (mask is None or mask[m]) and self.psi[m] > 0:
                flat[m].normal_(generator=generator)
        if copied:
            for block, part in zip(blocks, flat.split(sizes, dim=1), strict=True):
                block.copy_(part)
        return blocks

    def update(self, active: np.ndarray) -> None:
        """One update phase (K_t gradient iterations) for the members where ``active``."""
        mask = torch.from_numpy(np.asarray(active, dtype=bool))
        full = bool(mask.all())
        mask_or_none = None if full else mask
        if self.averages:
            self.actor_inner.copy_(self.actor, mask_or_none)
            self.adversary_inner.copy_(self.adversary, mask_or_none)
        tau = torch.where(mask, self.config.tau, 0.0)
        beta = torch.where(mask, self.beta, 0.0)
        for _ in range(self.config.inner_steps):
            adversary_turn = (
                mask
                & self.has_adversary
                & torch.from_numpy(self.gradient_steps % self.adversary_every.numpy() == 0)
            )
            with hidden_precision(self.hidden_dtype):
                self._gradient_step(mask_or_none, adversary_turn)
            self.gradient_steps[np.asarray(active, dtype=bool)] += 1
            if self.averages:
                self.actor_mean.lerp_(self.actor_inner, beta)
                self.adversary_mean.lerp_(self.adversary_inner, beta)
            self.critic_target.lerp_(self.critic, tau)
            if self.cost_critic_target is not None and self.cost_critic is not None:
                self.cost_critic_target.lerp_(self.cost_critic, tau)
            self.actor_target.lerp_(self.actor_inner, tau)
            if self.any_adversary:
                self.adversary_target.lerp_(self.adversary_inner, tau)
        if self.averages:
            self.actor.lerp_(self.actor_mean, beta)
            self.adversary.lerp_(self.adversary_mean, beta)
        self.updates[np.asarray(active, dtype=bool)] += 1

    def _normalised_batch(self, mask: Tensor | None):
        batch = self.buffer.sample(
            self.config.batch_size, self.sample_rngs, None if mask is None else mask.numpy()
        )
        mean, std = (t[:, None] for t in self.normalizer.tensors())
        clip = self.normalizer.clip
        z = standardize(batch.obs, mean, std, clip)
        z_next = standardize(batch.next_obs, mean, std, clip)
        return z, batch.actions, batch.rewards, z_next, batch.terminated, batch.costs

    def critic_targets(
        self,
        rewards: Tensor,
        z_next: Tensor,
        terminated: Tensor,
        critic_target: StackedMLP | None = None,
    ) -> Tensor:
        """Eq D6 ``y = r + γ(1−d)·Q'(s', (1−α)μ'(s') + αν'(s'))``; PR-MDP members use
        ``(1−α)Q'(s', μ'(s')) + αQ'(s', ν'(s'))`` instead. With the cost critic's target
        and the costs as ``rewards``, the cost critic's targets."""
        target = self.critic_target if critic_target is None else critic_target
        with torch.no_grad():
            mu_next = self.actor_target(z_next)
            nu_next = self.adversary_actions(self.adversary_target, z_next)
            q_next = self.by_kind(
                lambda m: self.mixed_q(target, z_next, mu_next, nu_next, m),
                lambda m: self.probabilistic_q(target, z_next, mu_next, nu_next, m),
            )
            return rewards + self.config.gamma * (1.0 - terminated) * q_next

    def mixed_q(
        self, critic: StackedMLP, z: Tensor, mu: Tensor, nu: Tensor, members: Tensor | None
    ) -> Tensor:
        """``Q(s, (1−α)μ(s) + αν(s))`` ``(k, N)`` for ``members`` (eq D5's mixed action)."""
        alpha = take(self.alpha, members).view(-1, 1, 1)
        mu, nu = take(mu, members), take(nu, members)
        mixed = (1 - alpha) * mu + alpha * nu
        return critic_forward(critic.select(members), take(z, members), mixed)

    def probabilistic_q(
        self, critic: StackedMLP, z: Tensor, mu: Tensor, nu: Tensor, members: Tensor | None
    ) -> Tensor:
        """PR-MDP's ``(1−α)Q(s, μ(s)) + αQ(s, ν(s))`` ``(k, N)`` for ``members``."""
        n = z.shape[1]
        z, mu, nu = take(z, members), take(mu, members), take(nu, members)
        q = critic_forward(critic.select(members), z.repeat(1, 2, 1), torch.cat([mu, nu], dim=1))
        a = take(self.alpha, members).view(-1, 1)
        return (1 - a) * q[:, :n] + a * q[:, n:]

    def player_objective(self, z: Tensor) -> Tensor:
        """Per-member ``J`` on states ``z`` (mean over the batch); the agent ascends it, the
        adversary descends it.

        Mixed members: ``J = Q(s, (1−α)μ(s) + αν(s))``, so one backward pass gives both
        policy gradients of eq D8, ``∇_θ J = (1−α)∇μ ∇_a Q`` and ``∇_ω J = α∇ν ∇_a Q``.
        PR-MDP: ``J = (1−α)Q(s, μ(s)) + αQ(s, ν(s))``. DDPG: ``J = Q(s, μ(s))``.
        A constrained population: ``(J − λ J_c) / (1 + λ)``, ``J_c`` the same on ``Q_c``.
        """
        mu = self.actor_inner(z)
        nu = self.adversary_actions(self.adversary_inner, z) if self.any_adversary else None

        def objective(critic: StackedMLP) -> Tensor:
            if nu is None:
                return critic_forward(critic, z, mu).mean(dim=1)
            return self.by_kind(
                lambda m: self.mixed_q(critic, z, mu, nu, m),
                lambda m: self.probabilistic_q(critic, z, mu, nu, m),
            ).mean(dim=1)

        critics = [self.critic, *([self.cost_critic] if self.cost_critic is not None else [])]
        j = [objective(c) for c in critics]
        if len(j) == 1:
            return j[0]
        lam = self.multiplier_tensor()
        return (j[0] - lam * j[1]) / (1.0 + lam)

    def multiplier_tensor(self) -> Tensor:
        """The members' ``λ`` ``(P,)`` as float32 (zeros without a constraint)."""
        if self.multiplier is None:
            return torch.zeros(self.members)
        return torch.from_numpy(self.multiplier.value.astype(np.float32))

    def _player_steps(
        self,
        agent_grad: Tensor,
        adversary_grad: Tensor | None,
        mask: Tensor | None,
        adversary_turn: Tensor,
    ) -> None:
        """The SGLD steps of eqs D9–D10: the agent's with its gradient of −J for the members in
        ``mask``, the adversary's with its gradient of J where ``adversary_turn`` (when any
        member has an adversary), each with its members' Langevin draws."""
        if not self.any_adversary:
            self.actor_opt.step([agent_grad], self._noise([self.actor_inner.flat], mask), mask)
            return
        assert adversary_grad is not None  # computed whenever a member has an adversary
        noise = self._noise([self.actor_inner.flat, self.adversary_inner.flat], mask)
        self.actor_opt.step([agent_grad], noise[:1] if noise else None, mask)
        self.adversary_opt.step([adversary_grad], noise[1:] if noise else None, adversary_turn)

    def compiled(self) -> bool:
        """Whether the gradient steps take the compiled kernels
        (:mod:`skyshield.agents.update_kernels`): every float32 update, whatever the
        population and torch's threads (so a member computes the same way in any population),
        except inside :func:`skyshield.mlp_kernels.disabled`, which keeps the torch passes."""
        return self.hidden_dtype is None and mlp_kernels.enabled()

    def _gradient_step(self, mask: Tensor | None, adversary_turn: Tensor) -> None:
        z, actions, rewards, z_next, terminated, costs = self._normalised_batch(mask)
        if self.compiled():
            self._compiled_gradient_step(
                mask, adversary_turn, z, actions, rewards, z_next, terminated, costs
            )
            return
        critic_loss = self._critic_step(
            self.critic, self.critic_target, self.critic_opt, rewards, z, actions, z_next,
            terminated, mask,
        )  # fmt: skip
        if self.cost_critic is not None:
            assert costs is not None and self.cost_critic_opt is not None
            cost_loss = self._critic_step(
                self.cost_critic, self.cost_critic_target, self.cost_critic_opt, costs, z,
                actions, z_next, terminated, mask,
            )  # fmt: skip
            self.last_losses["cost_critic"] = cost_loss.detach().float().numpy().astype(float)

        j = self.player_objective(z)
        if self.any_adversary:
            actor, adversary = self.actor_inner, self.adversary_inner
            grads = torch.autograd.grad(j.sum(), actor.params + adversary.params)
            n = len(actor.params)
            agent_grad = actor.flat_grad(grads[:n]).neg_()  # the agent minimises −J (eq D9)
            self._player_steps(agent_grad, adversary.flat_grad(grads[n:]), mask, adversary_turn)
        else:
            grads = torch.autograd.grad(-j.sum(), self.actor_inner.params)
            self._player_steps(self.actor_inner.flat_grad(grads), None, mask, adversary_turn)
        self.last_losses["critic"] = critic_loss.detach().float().numpy().astype(np.float64)
        self.last_losses["actor"] = (-j).detach().float().numpy().astype(np.float64)

    def _critic_step(
        self, critic, critic_target, optimiser, rewards, z, actions, z_next, terminated, mask
    ) -> Tensor:
        """One Adam step of ``critic`` on eq D7 (targets from ``critic_target``); returns the
        per-member losses."""
        y = self.critic_targets(rewards, z_next, terminated, critic_target)
        q = critic_forward(critic, z, actions)
        loss = ((q - y) ** 2).mean(dim=1)  # eq D7, per member
        grads = torch.autograd.grad(loss.sum(), critic.params)
        optimiser.step([critic.flat_grad(grads)], mask)
        return loss

    def _kernels(self) -> _KernelState:
        """The compiled kernels' views of this population (made at first use)."""
        if self._kernel_state is None:
            self._kernel_state = _KernelState(self)
        return self._kernel_state

    def _compiled_gradient_step(
        self,
        mask: Tensor | None,
        adversary_turn: Tensor,
        z: Tensor,
        actions: Tensor,
        rewards: Tensor,
        z_next: Tensor,
        terminated: Tensor,
        costs: Tensor | None,
    ) -> None:
        """:meth:`_gradient_step` through the compiled kernels, the same steps in the same
        order (critic gradient, Adam, players' gradients, SGLD steps), for the members in
        ``mask`` only."""
        state = self._kernels()
        members = np.arange(self.members) if mask is None else np.flatnonzero(mask.numpy())
        flags = (state.alpha, state.probabilistic, state.has_adversary)
        batch = (z.numpy(), actions.numpy())
        following = (z_next.numpy(), terminated.numpy(), members, *flags, self.config.gamma)
        update_kernels.critic_gradient(
            state.critic, state.critic_target, state.actor_target, state.adversary_target,
            state.actor_widths, state.critic_widths, *batch, rewards.numpy(), *following,
            state.critic_grad.numpy(), state.critic_loss,
        )  # fmt: skip
        self.critic_opt.step([state.critic_grad], mask)
        cost = state.cost
        if cost is not None:
            assert costs is not None and self.cost_critic_opt is not None
            update_kernels.critic_gradient(
                cost.critic, cost.critic_target, state.actor_target, state.adversary_target,
                state.actor_widths, cost.widths, *batch, costs.numpy(), *following,
                cost.critic_grad.numpy(), cost.critic_loss,
            )  # fmt: skip
            self.cost_critic_opt.step([cost.critic_grad], mask)
            self.last_losses["cost_critic"] = cost.critic_loss.astype(np.float64)
        costs_args = (
            (cost.critic, cost.widths, self.multiplier_tensor().numpy(), cost.objective)
            if cost is not None
            else ()
        )
        update_kernels.player_gradients(
            state.critic, state.actor, state.adversary, state.actor_widths,
            state.critic_widths, z.numpy(), members, *flags, state.actor_grad.numpy(),
            state.adversary_grad.numpy(), state.objective, *costs_args,
        )  # fmt: skip
        self._player_steps(state.actor_grad, state.adversary_grad, mask, adversary_turn)
        self.last_losses["critic"] = state.critic_loss.astype(np.float64)
        self.last_losses["actor"] = -state.objective.astype(np.float64)


class _KernelState:
    """What the compiled gradient steps of a :class:`Population` read and write: NumPy views
    of its flat networks (the kernels read the parameters the optimisers update in place),
    the layer widths, per-member switches, and gradient and loss buffers kept across steps
    (rows of inactive members keep their last values, as the optimisers skip them)."""

    def __init__(self, pop: Population) -> None:
        def view(net: StackedMLP) -> np.ndarray:
            return net.flat.detach().numpy()

        self.critic, self.critic_target = view(pop.critic), view(pop.critic_target)
        self.actor, self.adversary = view(pop.actor_inner), view(pop.adversary_inner)
        self.actor_target = view(pop.actor_target)
        self.acting_actor = view(pop.actor)  # the outer θ (the same as the inner one at β = 1)
        self.perturbed = np.flatnonzero(pop.obs_eps.numpy() > 0)  # AdvDDPG's acting members
        self.adversary_target = view(pop.adversary_target)
        hidden = list(pop.config.hidden)
        self.actor_widths = np.array([OBS_DIM, *hidden, ACT_DIM], dtype=np.int64)
        self.critic_widths = np.array([OBS_DIM + ACT_DIM, *hidden, 1], dtype=np.int64)
        self.alpha = pop.alpha.numpy().astype(np.float32)
        self.probabilistic = pop.probabilistic.numpy().astype(np.bool_)
        self.has_adversary = pop.has_adversary.numpy().astype(np.bool_)
        self.critic_grad = torch.zeros_like(pop.critic.flat)
        self.actor_grad = torch.zeros_like(pop.actor_inner.flat)
        self.adversary_grad = torch.zeros_like(pop.adversary_inner.flat)
        self.critic_loss = np.zeros(pop.members, dtype=np.float32)
        self.objective = np.zeros(pop.members, dtype=np.float32)
        self.cost = _CostKernelState(pop) if pop.cost_critic is not None else None


class _CostKernelState:
    """The cost critic's part of :class:`_KernelState`: its views, its gradient and loss
    buffers, and the players' ``J_c``."""

    def __init__(self, pop: Population) -> None:
        assert pop.cost_critic is not None and pop.cost_critic_target is not None
        self.critic = pop.cost_critic.flat.detach().numpy()
        self.critic_target = pop.cost_critic_target.flat.detach().numpy()
        hidden = list(pop.config.cost_hidden or pop.config.hidden)
        self.widths = np.array([OBS_DIM + ACT_DIM, *hidden, 1], dtype=np.int64)
        self.critic_grad = torch.zeros_like(pop.cost_critic.flat)
        self.critic_loss = np.zeros(pop.members, dtype=np.float32)
        self.objective = np.zeros(pop.members, dtype=np.float32)
