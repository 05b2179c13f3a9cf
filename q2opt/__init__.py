"""q2opt: the application layer on top of both packages: the ``q2opt`` command and the helpers
that it and the benchmarks share.

``grasp_gym`` (the env) and ``sb3_q2opt`` (the algorithm) do not import each other; this package
imports both. :mod:`q2opt.cli` is the command (``q2opt = "q2opt.cli:main"``),
:mod:`q2opt.evaluation` success rates, periodic evaluation to a csv and learning-curve plots,
:mod:`q2opt.progress` the progress lines it prints when its output is not a terminal.
"""

from __future__ import annotations

from q2opt.evaluation import (
    EVAL_CSV_FIELDS,
    EvalCsvCallback,
    evaluate,
    plot_learning_curve,
    scripted_success,
    success_rate,
)
from q2opt.progress import ProgressLine, ProgressLogCallback

__version__ = "0.1.0"

__all__ = [
    "EVAL_CSV_FIELDS",
    "EvalCsvCallback",
    "ProgressLine",
    "ProgressLogCallback",
    "evaluate",
    "plot_learning_curve",
    "scripted_success",
    "success_rate",
]
