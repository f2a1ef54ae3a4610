"""Meta-World evaluation (docs/design.md, Evaluation: Meta-World; paper Tables 7/8): per task
and seed one episode over the full 500-step horizon, all seeds of a task batched.

    rows = evaluate(Config(checkpoint=..., tasks=("ML45",), seeds=10))   # EvalError if it cannot run
    python -m eval.metaworld --seeds 10                                    # the CLI: cli.py

evaluation.py (Config, evaluate), policies.py (expert, random, model), runner.py (the batched
episodes, in lanes), report.py (expert scores, rows, tables, the record), cli.py.
"""

from eval.errors import EvalError
from eval.metaworld.cli import main
from eval.metaworld.evaluation import (
    SHIPPED_CHECKPOINT,
    SHIPPED_EXPERT_RETURNS,
    Config,
    check_frame_renderer,
    evaluate,
    evaluate_policies,
)
from eval.metaworld.policies import expert_policy, model_policy, random_policy
from eval.metaworld.report import DEFAULT_WINDOW, expert_return, expert_returns_from_data, expert_score, write
from eval.metaworld.runner import run_task, run_tasks
from eval.policy import Policy

__all__ = [
    "DEFAULT_WINDOW",
    "SHIPPED_CHECKPOINT",
    "SHIPPED_EXPERT_RETURNS",
    "Config",
    "EvalError",
    "Policy",
    "check_frame_renderer",
    "evaluate",
    "evaluate_policies",
    "expert_policy",
    "expert_return",
    "expert_returns_from_data",
    "expert_score",
    "main",
    "model_policy",
    "random_policy",
    "run_task",
    "run_tasks",
    "write",
]
