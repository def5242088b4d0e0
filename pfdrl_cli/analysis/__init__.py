"""Analysis: compare metrics and reports, and a numpy API over runs (`load_run`)."""

from pfdrl_cli.analysis.api import Run, load_run

__all__ = ["Run", "load_run"]
