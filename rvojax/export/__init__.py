"""Export a trained policy for deployment without JAX: ``python -m rvojax.export POLICY
OUT_DIR`` or :func:`export_policy` (docs/deployment.md).

The export directory holds the actor's parameters (``params.npz``, plain arrays),
``policy.json`` (network, observation layout, every simulator constant, versions and
checksums), ``act.stablehlo`` (the batched ``act`` function as a serialized
``jax.export`` artifact), ``rvojax_runtime.py`` (:mod:`rvojax.runtime`, which runs
the policy with NumPy alone) and, on request, ``act.onnx`` (an ONNX model of ``act``).

Modules: :mod:`~rvojax.export.artifacts` writes and checks the directory,
:mod:`~rvojax.export.onnx_model` builds the ONNX graph,
:mod:`~rvojax.export.cli` is the command line.
"""

from rvojax.export.artifacts import (
    STABLEHLO_FILE,
    ExportError,
    actor_arrays,
    check_export,
    export_policy,
    load_stablehlo,
    policy_metadata,
)
from rvojax.export.cli import main
from rvojax.export.onnx_model import ONNX_FILE, build_onnx_model, onnx_session, run_onnx

__all__ = [
    "ONNX_FILE",
    "STABLEHLO_FILE",
    "ExportError",
    "actor_arrays",
    "build_onnx_model",
    "check_export",
    "export_policy",
    "load_stablehlo",
    "main",
    "onnx_session",
    "policy_metadata",
    "run_onnx",
]
