"""Export a trained policy for deployment without JAX: ``python -m rvojax.export POLICY
OUT_DIR`` or :func:`export_policy` (docs/deployment.md).

The export directory holds the actor's parameters (``params.npz``, plain arrays),
``policy.json`` (network, observation layout, every simulator constant, versions and
checksums), ``act.stablehlo`` (the batched ``act`` function as a serialized
``jax.export`` artifact) and ``rvojax_runtime.py`` (:mod:`rvojax.runtime`, which runs
the policy with NumPy alone).

Modules: :mod:`~rvojax.export.artifacts` writes and checks the directory,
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

__all__ = [
    "STABLEHLO_FILE",
    "ExportError",
    "actor_arrays",
    "check_export",
    "export_policy",
    "load_stablehlo",
    "main",
    "policy_metadata",
]
