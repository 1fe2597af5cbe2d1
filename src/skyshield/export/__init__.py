"""Export for onboard use: a member's actor as ONNX, a meta-policy as an ONNX bundle.

See :mod:`skyshield.export.actor`, :mod:`skyshield.export.bundle` and docs/deployment.md.
Needs the optional ``export`` extra (``onnx``; ``onnxruntime`` to run and check the result).
"""
