"""The names the command line offers, with their one-line descriptions.

A leaf module (the standard library only), so that building the ``skyshield`` parser —
``--help``, ``--version``, a usage error — imports neither PyTorch, SciPy nor Numba. Each
registry owns its entries (:mod:`skyshield.attacks.registry`, :mod:`skyshield.meta.registry`,
:mod:`skyshield.agents.algorithms`, …) and checks the names asked for at run time; this
module repeats their names for the parser's help text, and ``tests/test_cli.py`` asserts
that the two agree. Registering a new algorithm, attack, sampler, mode, scenario, encounter
model or campaign means adding its name here too (the test says which is missing).
"""

from __future__ import annotations

#: Observation attacks (:data:`skyshield.attacks.registry.OBSERVATION_ATTACKS`).
OBSERVATION_ATTACKS = ("frank-wolfe", "pgd", "fgsm", "uniform")
#: GNSS spoofers, on the position fix (:data:`skyshield.attacks.registry.SENSOR_ATTACKS`).
SENSOR_ATTACKS = ("gnss-constant", "gnss-drift", "gnss-zone")
#: Attacks on the intruder reports (:data:`skyshield.attacks.registry.SURVEILLANCE_ATTACKS`).
SURVEILLANCE_ATTACKS = ("offset-intruder", "ghost-intruder", "velocity-spoof")
#: What ``evaluate --attack`` takes (:data:`skyshield.attacks.registry.ATTACK_NAMES`).
ATTACK_NAMES = ("none", *OBSERVATION_ATTACKS, *SENSOR_ATTACKS)
#: Attacker models (:data:`skyshield.attacks.registry.THREAT_MODELS`).
THREAT_MODELS = {
    "grey-box": "every method attacked through the DDPG surrogate",
    "white-box": "every method attacked through its own networks (a meta-policy: the member "
    "acting at that step)",
}
#: Training algorithms: ``name: (label, description, α)`` with α "required", a default, or
#: None where the algorithm has no adversary weight
#: (:data:`skyshield.agents.algorithms.ALGORITHMS`).
ALGORITHMS: dict[str, tuple[str, str, str | float | None]] = {
    "ddpg": ("DDPG", "DDPG (Lillicrap et al. 2016), the nominal policy", None),
    "ar-ddpg": (
        "AR-DDPG",
        "action-robust DDPG with SGLD mixed-Nash training (Algorithm 1)",
        "required",
    ),
    "pr-mdp": ("PR-MDP", "probabilistic-robust MDP (Tessler et al. 2019)", 0.1),
    "nr-mdp": ("NR-MDP", "noisy-robust MDP (Tessler et al. 2019)", 0.1),
    "adv-ddpg": (
        "AdvDDPG",
        "DDPG trained on FGSM-perturbed observations (Pattanaik et al. 2018)",
        None,
    ),
}
#: Meta-policy samplers (:data:`skyshield.meta.registry.SAMPLERS`).
SAMPLERS = (
    "dts",
    "ts",
    "ucb",
    "epsilon-greedy",
    "discounted-ucb",
    "sliding-window-ucb",
    "random",
    "glr-klucb",
    "m-ucb",
    "cusum-ucb",
)
#: Meta-policy modes (:data:`skyshield.meta.registry.MODES`).
MODES = {
    "calibrated": "sample from the posterior learned in calibration (the paper)",
    "online": "also reward the played arm with a live self-induced value shift",
    "adaptive": "fly the member a condition table rates best in the condition an attack "
    "detector reads (without a table: reward the played arm with how it flew)",
}
#: Built-in scenarios (:data:`skyshield.envs.scenarios.BUILTIN_SCENARIOS`).
SCENARIOS = ("train", "test", "realistic")
#: Built-in encounter models (:data:`skyshield.envs.encounters.BUILTIN_MODELS`).
ENCOUNTER_MODELS = ("standard",)
#: Encounter streams (:data:`skyshield.evaluation.encounters.STREAMS`).
STREAMS = ("tuning", "sealed")
#: Built-in attack campaigns (:data:`skyshield.evaluation.campaign.BUILTIN_CAMPAIGNS`).
CAMPAIGNS = ("paper-grid", "clean-pgd-clean", "threat-switch")
#: Job executors (:data:`skyshield.parallel.EXECUTORS`).
EXECUTORS = ("local", "ray")
