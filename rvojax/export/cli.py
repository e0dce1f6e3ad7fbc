"""The command line: ``python -m rvojax.export POLICY OUT_DIR``.

Every bad input (an unknown policy, a corrupt policy file, an output path that is not
usable) ends as exactly one ``error: ...`` line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import NoReturn

from rvojax.export.artifacts import ExportError, check_export, export_policy
from rvojax.policy import CheckpointError, load_policy
from rvojax.validation import ConfigError

USER_ERRORS = (ExportError, CheckpointError, ConfigError)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: ...``, exit status 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python -m rvojax.export",
        description="Export a trained RL-RVO policy for deployment without JAX: params.npz, "
        "policy.json, act.stablehlo (jax.export), rvojax_runtime.py (NumPy-only runtime) and, "
        "with --onnx, act.onnx in OUT_DIR; then check that each acts as the JAX policy does "
        "(docs/deployment.md).",
        epilog='Example: python -m rvojax.export default out/ && python -c "import sys; '
        "sys.path.insert(0, 'out'); import rvojax_runtime as rt; print(rt.load('out'))\"",
    )
    parser.add_argument(
        "policy",
        metavar="POLICY",
        help="a shipped policy name (e.g. default), a policy directory or policy.npz file, "
        "or a training run directory (the policy it hands over: best/, or final/ where "
        "the run keeps its final one)",
    )
    parser.add_argument(
        "out_dir",
        metavar="OUT_DIR",
        help="a new or empty directory, or an earlier export (its files are replaced)",
    )
    parser.add_argument(
        "--onnx",
        action="store_true",
        help="also write act.onnx, the same batched act function as an ONNX model (opset "
        "17, symbolic batch) for ONNX Runtime or TensorRT; needs pip install 'rvojax[onnx]'",
    )
    parser.add_argument(
        "--no-check",
        action="store_true",
        help="skip the agreement check of the NumPy runtime, the StableHLO artifact and "
        "the ONNX model with the JAX policy",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        policy = load_policy(args.policy)
        out = export_policy(policy, args.out_dir, check=False, onnx=args.onnx)
        errors = None if args.no_check else check_export(out, policy)
    except USER_ERRORS as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    summary = {
        "policy": args.policy,
        "out_dir": str(out),
        "files": sorted(p.name for p in out.iterdir()),
    }
    if errors is not None:
        summary["max_abs_action_difference"] = errors
    print(json.dumps(summary))
    return 0
