"""Evaluation of BallBeam-v0 agents: scenarios, runs, the leaderboard store, tables and plots.

``python evaluate.py`` is the command line; this package is its library::

    from ballbeam_eval import EvalOptions, evaluate
    summary = evaluate(EvalOptions(agents=["pid_lqr"], scenarios=["sine"], jobs=2))
"""

from ballbeam_eval.evaluation import EvalOptions, EvalSummary, UserError, evaluate, replot, show_leaderboard
from ballbeam_eval.scenarios import Scenario, ScenarioError, available_scenarios, resolve_scenarios
from ballbeam_eval.store import SCHEMA_VERSION, Store, StoreError

__all__ = [
    "EvalOptions",
    "EvalSummary",
    "UserError",
    "evaluate",
    "show_leaderboard",
    "replot",
    "Scenario",
    "ScenarioError",
    "available_scenarios",
    "resolve_scenarios",
    "Store",
    "StoreError",
    "SCHEMA_VERSION",
]
