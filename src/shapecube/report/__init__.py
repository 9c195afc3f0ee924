"""Reporting: the paper's figures (``figures``), the report and the comparison of runs as
Markdown with their tables (``markdown``), and the summary printed at the end of a run
(``run_summary``)."""

from shapecube.report.markdown import write_compare, write_report

__all__ = ["write_compare", "write_report"]
