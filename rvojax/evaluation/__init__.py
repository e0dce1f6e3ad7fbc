"""The paper's evaluation protocol (docs/method.md section 7), batched:
``python eval.py --help`` or ``python -m rvojax.evaluation --help``.

Modules, lowest first (each imports only those above it):

* :mod:`~rvojax.evaluation.paper`: the paper's reported numbers.
* :mod:`~rvojax.evaluation.protocol`: settings, episode seeds, metrics, results.
* :mod:`~rvojax.evaluation.policies`: baselines and trained networks as evaluated.
* :mod:`~rvojax.evaluation.workers`: compiled-program cache, persistent compilation
  cache, worker processes.
* :mod:`~rvojax.evaluation.runner`: :class:`Evaluator` (one setting) and
  :func:`evaluate` (all of them).
* :mod:`~rvojax.evaluation.report`: markdown tables, ``results.json``, the output
  directory.
* :mod:`~rvojax.evaluation.figures`: the PNG figures (imports matplotlib; loaded only
  when figures are written).
* :mod:`~rvojax.evaluation.cli`: the command line.

Example::

    from rvojax.evaluation import evaluate, markdown_table
    results = evaluate(["default", "orca"], scenarios=["circle"], robots=[10], episodes=20)
    print(markdown_table(results))
"""

from rvojax.evaluation.cli import build_parser, main
from rvojax.evaluation.paper import PAPER_RESULTS
from rvojax.evaluation.policies import BUILTIN_POLICIES, EvalPolicy, policy_label, resolve_policy
from rvojax.evaluation.protocol import (
    CONDITIONS,
    DEFAULT_CONDITIONS,
    DEFAULT_EPISODES,
    DEFAULT_ROBOTS,
    DEFAULT_SCENARIOS,
    SCENARIO_IDS,
    SUMMARY_KEYS,
    EvaluationError,
    PaddedScenario,
    SettingResult,
    build_scenario,
    condition_params,
    episode_keys,
    parse_list,
    parse_robots,
    summarize,
)
from rvojax.evaluation.report import default_out_dir, markdown_table, write_outputs
from rvojax.evaluation.runner import Evaluator, draw_episodes, evaluate, plan_settings
from rvojax.evaluation.workers import default_cache_dir, enable_compilation_cache

__all__ = [
    "BUILTIN_POLICIES",
    "CONDITIONS",
    "DEFAULT_CONDITIONS",
    "DEFAULT_EPISODES",
    "DEFAULT_ROBOTS",
    "DEFAULT_SCENARIOS",
    "PAPER_RESULTS",
    "SCENARIO_IDS",
    "SUMMARY_KEYS",
    "EvalPolicy",
    "EvaluationError",
    "Evaluator",
    "PaddedScenario",
    "SettingResult",
    "build_parser",
    "build_scenario",
    "condition_params",
    "default_cache_dir",
    "default_out_dir",
    "draw_episodes",
    "enable_compilation_cache",
    "episode_keys",
    "evaluate",
    "main",
    "markdown_table",
    "parse_list",
    "parse_robots",
    "plan_settings",
    "policy_label",
    "resolve_policy",
    "summarize",
    "write_outputs",
]
