"""One trained member's actor as an ONNX graph: raw observation in, IFDS parameters out.

The graph holds everything between the sensor and the flow field, so an onboard computer
needs only an ONNX runtime (no torch, no SkyShield)::

    observation (B, 9) float32   raw eq-4 layout: goal − P, obstacle − P, obstacle velocity
      → Sub(mean) → Div(std) → Clip(±clip)        the agent's normaliser (RunningNormalizer)
      → [MatMul(Wᵀ) → Add(b) → Relu] × 3 → MatMul(Wᵀ) → Add(b) → Tanh      the actor μ
      = action (B, 3) float32     in [−1, 1]³ (what the Gymnasium env takes)
      → Mul(½(high − low)) → Add(low + ½(high − low))                      action_to_params
      = params (B, 3) float32     (ρ0, σ0, ϑ) ∈ [0.1, 3]³ (what the IFDS flow field takes)

Every constant is the float32 tensor the torch path computes with (the normaliser's mean and
std as :meth:`~skyshield.agents.normalizer.RunningNormalizer.tensors` gives them), so the two
agree to float32 rounding. The graph is written with ``onnx.helper`` from the weights (no
tracing: the exporter needs neither ``torch.onnx`` nor ``onnxscript``), at opset 17 by
default and the lowest IR version the opset allows (8), so that older runtimes read it.

What is **not** in the graph: the observation itself (built from the navigation solution
and the intruder reports, ``DeconflictionSim.observe``), the IFDS flow field that turns the
parameters into a velocity command, and the run-time assurance shield (docs/deployment.md).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from skyshield._version import __version__
from skyshield.envs.simulator import ACT_DIM, OBS_DIM, PARAM_HIGH, PARAM_LOW
from skyshield.errors import ConfigError
from skyshield.io import atomic_write_bytes
from skyshield.networks import mlp_layers

#: The lowest opset the exporter writes (Clip's bounds as inputs, opset ≥ 11; 17 is the
#: floor the deployment targets promise) and the default.
MIN_OPSET = 17
DEFAULT_OPSET = 17
#: The lowest IR version an opset allows (8 for opsets 17 and 18), so that older runtimes
#: read the file.
MIN_IR_VERSION = 8
#: The largest difference from the torch actor on the parameters that an export accepts.
PARITY_TOLERANCE = 1e-5
INPUT = "observation"
OUTPUTS = ("params", "action")
#: The observation's layout (eq 4), in the graph's metadata.
OBSERVATION_LAYOUT = (
    "goal_dx",
    "goal_dy",
    "goal_dz",
    "obstacle_dx",
    "obstacle_dy",
    "obstacle_dz",
    "obstacle_vx",
    "obstacle_vy",
    "obstacle_vz",
)


def require_onnx():
    """The ``onnx`` module, or a ConfigError saying how to install it."""
    try:
        import onnx
    except ImportError:
        raise ConfigError(
            "exporting to ONNX needs the 'export' extra: pip install 'skyshield[export]'"
        ) from None
    return onnx


def actor_model(agent: Any, opset: int = DEFAULT_OPSET):
    """The ONNX ``ModelProto`` of ``agent``'s actor μ with its normaliser and the action
    scaling inside (see the module docstring).

    Args:
        agent: a :class:`~skyshield.agents.TrainedAgent` (or any object with ``actor``, a
            SkyShield :class:`~skyshield.networks.Actor`, ``normalizer`` and ``name``).
        opset: the ONNX opset, ≥ 17.

    Raises:
        ConfigError: opset below 17, an actor that is not a plain SkyShield MLP, or no onnx.
    """
    onnx = require_onnx()
    from onnx import TensorProto, helper, numpy_helper

    if int(opset) < MIN_OPSET:
        raise ConfigError(f"opset must be ≥ {MIN_OPSET}, got {opset}")
    layers = mlp_layers(agent.actor)
    if layers is None:
        raise ConfigError(f"{agent!r}: its actor is not a SkyShield MLP; it cannot be exported")
    mean, std = (t.detach().cpu().numpy().astype(np.float32) for t in agent.normalizer.tensors())
    clip = float(agent.normalizer.clip)
    scale = np.full(ACT_DIM, 0.5 * (PARAM_HIGH - PARAM_LOW), dtype=np.float32)
    offset = np.full(ACT_DIM, PARAM_LOW + 0.5 * (PARAM_HIGH - PARAM_LOW), dtype=np.float32)
    init = [
        numpy_helper.from_array(mean, "obs_mean"),
        numpy_helper.from_array(std, "obs_std"),
        numpy_helper.from_array(np.array(-clip, dtype=np.float32), "clip_low"),
        numpy_helper.from_array(np.array(clip, dtype=np.float32), "clip_high"),
        numpy_helper.from_array(scale, "param_scale"),
        numpy_helper.from_array(offset, "param_offset"),
    ]
    nodes = [
        helper.make_node("Sub", [INPUT, "obs_mean"], ["centred"], name="normalise_sub"),
        helper.make_node("Div", ["centred", "obs_std"], ["scaled"], name="normalise_div"),
        helper.make_node("Clip", ["scaled", "clip_low", "clip_high"], ["h0"], name="clip"),
    ]
    last = len(layers) - 1
    for i, (_, weight_t, bias) in enumerate(layers):
        init += [
            numpy_helper.from_array(weight_t.cpu().numpy().astype(np.float32), f"W{i}"),
            numpy_helper.from_array(bias.cpu().numpy().astype(np.float32), f"b{i}"),
        ]
        nodes += [
            helper.make_node("MatMul", [f"h{i}", f"W{i}"], [f"m{i}"], name=f"matmul{i}"),
            helper.make_node("Add", [f"m{i}", f"b{i}"], [f"a{i}"], name=f"bias{i}"),
        ]
        out = "pre_tanh" if i == last else f"h{i + 1}"
        if i == last:
            nodes.append(helper.make_node("Identity", [f"a{i}"], [out], name="logits"))
        else:
            nodes.append(helper.make_node("Relu", [f"a{i}"], [out], name=f"relu{i}"))
    nodes += [
        helper.make_node("Tanh", ["pre_tanh"], ["action"], name="tanh"),
        helper.make_node("Mul", ["action", "param_scale"], ["scaled_action"], name="scale"),
        helper.make_node("Add", ["scaled_action", "param_offset"], ["params"], name="offset"),
    ]
    graph = helper.make_graph(
        nodes,
        f"skyshield_actor_{agent.name}",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", OBS_DIM])],
        [
            helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", ACT_DIM])
            for name in OUTPUTS
        ],
        init,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", int(opset))],
        producer_name="skyshield",
        producer_version=__version__,
        doc_string=(
            f"SkyShield actor {agent.name}: raw observation (batch, 9) float32 -> params "
            f"(rho0, sigma0, theta) in [{PARAM_LOW}, {PARAM_HIGH}] and action in [-1, 1]"
        ),
    )
    model.ir_version = max(MIN_IR_VERSION, helper.find_min_ir_version_for(list(model.opset_import)))
    spec = getattr(agent, "spec", None)
    helper.set_model_props(
        model,
        {
            "skyshield_version": __version__,
            "member": str(agent.name),
            "algorithm": str(getattr(spec, "algorithm", "")),
            "alpha": f"{float(getattr(agent, 'alpha', 0.0)):g}",
            "observation": ",".join(OBSERVATION_LAYOUT),
            "params": "rho0,sigma0,theta",
            "param_low": f"{PARAM_LOW:g}",
            "param_high": f"{PARAM_HIGH:g}",
        },
    )
    onnx.checker.check_model(model, full_check=True)
    return model


def export_actor(agent: Any, path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Write ``agent``'s actor graph (:func:`actor_model`) to ``path`` atomically."""
    return atomic_write_bytes(path, actor_model(agent, opset).SerializeToString())


def sha256_file(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def parity_observations(agent: Any, count: int = 10_000, seed: int = 0) -> np.ndarray:
    """``(count, 9)`` float32 test observations for a parity check, from an explicit seed:
    the agent's training distribution widened to mean ± 4 std, and 1% of them far outside
    (± 50 std), where the Clip node bounds the normalised input."""
    rng = np.random.default_rng(seed)
    mean, std = agent.normalizer.mean, agent.normalizer.std
    obs = mean + std * rng.uniform(-4.0, 4.0, size=(count, OBS_DIM))
    far = rng.random(count) < 0.01
    obs[far] = mean + std * rng.uniform(-50.0, 50.0, size=(int(far.sum()), OBS_DIM))
    return obs.astype(np.float32)


def parity(
    agent: Any, model_path: str | Path, observations: np.ndarray | None = None
) -> dict[str, Any]:
    """Max absolute difference between onnxruntime on ``model_path`` and the torch agent, on
    the parameters and on the actions (default: :func:`parity_observations`).

    Raises:
        ConfigError: onnxruntime is not installed.
    """
    from skyshield.envs.simulator import action_to_params

    session = inference_session(model_path)
    obs = parity_observations(agent) if observations is None else np.asarray(observations)
    obs = obs.astype(np.float32)
    params, action = session.run(list(OUTPUTS), {INPUT: obs})
    torch_action = agent.predict(obs.astype(np.float64))
    torch_params = action_to_params(torch_action)
    return {
        "observations": int(obs.shape[0]),
        "max_abs_diff_params": float(np.max(np.abs(params.astype(np.float64) - torch_params))),
        "max_abs_diff_action": float(np.max(np.abs(action.astype(np.float64) - torch_action))),
    }


def inference_session(path: str | Path, threads: int | None = None):
    """An onnxruntime ``InferenceSession`` on the CPU (ConfigError without onnxruntime)."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ConfigError(
            "running an exported model needs onnxruntime: pip install 'skyshield[export]'"
        ) from None
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


__all__ = [
    "DEFAULT_OPSET",
    "INPUT",
    "MIN_OPSET",
    "OBSERVATION_LAYOUT",
    "OUTPUTS",
    "PARITY_TOLERANCE",
    "actor_model",
    "export_actor",
    "inference_session",
    "parity",
    "parity_observations",
]
