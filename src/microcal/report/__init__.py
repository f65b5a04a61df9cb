"""microcal.report: the figures (:mod:`.plots`) and the self-contained HTML report (:mod:`.html`).

Import :func:`build_report` / :func:`write_report` / :func:`load_results`
from here; matplotlib is loaded (Agg backend) only when this package is.
"""

from microcal.report.html import build_report, load_results, write_report

__all__ = ["build_report", "write_report", "load_results"]
