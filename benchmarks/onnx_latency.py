"""Single-observation latency of an exported actor on onnxruntime against torch, same run.

The shipped DDPG reference (paper networks, 3 × 128), one raw observation per call, one
thread for both runtimes:

* ``torch_predict_us``: ``TrainedAgent.predict(obs)``, the library's path (checks, the
  normaliser, the actor, NumPy out);
* ``torch_forward_us``: the bare torch forward of the same (normalise + actor, no_grad);
* ``onnxruntime_us``: ``InferenceSession.run`` of the exported graph (normaliser, actor and
  the parameter scaling inside), float32 in, both outputs out.

And one step of the calibrated meta-policy (six arms, a decision every 10 steps): the
library's ``MetaPolicy.predict`` against ``examples/fly_onnx_bundle.py``'s
``OnboardMetaPolicy.act`` on the exported bundle.

Each figure is the median over rounds that alternate the runtimes (the machine is shared:
alternating keeps a burst of load from landing on one side only). Prints one JSON line.
"""

from __future__ import annotations

import importlib.util
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from skyshield import pretrained
from skyshield.export.actor import export_actor, inference_session
from skyshield.export.bundle import export_bundle

ROUNDS = 15
CALLS = 400


def per_call_us(fn, calls: int = CALLS) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    torch.set_num_threads(1)
    agent = pretrained.load("ddpg")
    meta = pretrained.load("meta-dts")
    rng = np.random.default_rng(0)
    obs64 = agent.normalizer.mean + agent.normalizer.std * rng.normal(size=(CALLS, 9))
    obs32 = obs64.astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        session = inference_session(export_actor(agent, Path(tmp) / "ddpg.onnx"), threads=1)
        export_bundle(meta, Path(tmp) / "bundle")
        spec = importlib.util.spec_from_file_location(
            "fly_onnx_bundle",
            Path(__file__).resolve().parents[1] / "examples" / "fly_onnx_bundle.py",
        )
        assert spec is not None and spec.loader is not None
        example = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(example)
        onboard = example.OnboardMetaPolicy(example.Bundle(Path(tmp) / "bundle"))
    meta.reset(1)
    state = {"i": 0}

    def nxt() -> int:
        state["i"] = (state["i"] + 1) % CALLS
        return state["i"]

    def torch_forward():
        with torch.no_grad():
            agent.actor(agent.normalize(torch.from_numpy(obs32[nxt()][None])))

    figures: dict[str, list[float]] = {
        k: [] for k in ("predict", "forward", "ort", "meta", "bundle")
    }
    for _ in range(ROUNDS):
        figures["predict"].append(per_call_us(lambda: agent.predict(obs64[nxt()])))
        figures["ort"].append(
            per_call_us(lambda: session.run(None, {"observation": obs32[nxt()][None]}))
        )
        figures["forward"].append(per_call_us(torch_forward))
        figures["meta"].append(per_call_us(lambda: meta.predict(obs64[nxt()])))
        figures["bundle"].append(per_call_us(lambda: onboard.act(obs64[nxt()])))
    med = {k: float(np.median(v)) for k, v in figures.items()}
    print(
        json.dumps(
            {
                "benchmark": "onnx_latency",
                "torch_predict_us": round(med["predict"], 1),
                "torch_forward_us": round(med["forward"], 1),
                "onnxruntime_us": round(med["ort"], 1),
                "speedup_vs_predict": round(med["predict"] / med["ort"], 2),
                "speedup_vs_forward": round(med["forward"] / med["ort"], 2),
                "meta_library_step_us": round(med["meta"], 1),
                "meta_bundle_step_us": round(med["bundle"], 1),
                "meta_speedup": round(med["meta"] / med["bundle"], 2),
                "threads": 1,
                "torch": torch.__version__,
                "onnxruntime": ort.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
