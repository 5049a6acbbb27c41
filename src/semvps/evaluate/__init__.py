"""Evaluation of the paper's tables and Monte-Carlo study on the synthetic scenes (paper §4).

- :mod:`.scenarios`: how a query is drawn (truth off the grid, reality vs model, GNSS/IMU prior);
- :mod:`.noise`: elastic distortion of label images (Simard 2003) and segmentation errors;
- :mod:`.methods`: combined / Dice / Jaccard / BF / skyline / GNSS prior, and the search functions;
- :mod:`.run`: :func:`evaluate`, every method on the same queries (Table III, Table VI);
- :mod:`.montecarlo`: :func:`montecarlo`, segmentation error vs positioning error (Fig. 6);
- :mod:`.calibrate`: :func:`calibrate`, Table I and the posterior temperature from runs;
- :mod:`.report`: Markdown / CSV / JSON tables and plots; ``python -m semvps.evaluate.report --regenerate``.
"""

from .calibrate import Calibration, calibrate, calibrate_runs, fit_table_i, fit_temperature
from .methods import ALL_METHODS, METHODS, resolve_search
from .montecarlo import MonteCarloResult, breakdown, montecarlo
from .noise import elastic_distort, parse_noise, segmentation_errors
from .run import EvaluationResult, evaluate, load_run
from .scenarios import SCENARIOS, draw_query

__all__ = ["ALL_METHODS", "METHODS", "SCENARIOS", "Calibration", "EvaluationResult", "MonteCarloResult", "breakdown",
           "calibrate", "calibrate_runs", "draw_query", "elastic_distort", "evaluate", "fit_table_i", "fit_temperature",
           "load_run", "montecarlo", "parse_noise", "regenerate", "resolve_search", "segmentation_errors", "summarize",
           "write_report"]

_REPORT = ("regenerate", "summarize", "write_report")


def __getattr__(name):
    # the report is imported on first use, so that ``python -m semvps.evaluate.report`` runs it fresh
    if name in _REPORT:
        from . import report

        return getattr(report, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
