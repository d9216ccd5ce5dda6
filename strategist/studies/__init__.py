"""Design studies and Monte-Carlo races: a study file's cases, run on Dask, one results row each.

``study`` parses and expands a study file, ``cases`` runs one case on a worker, ``runner``
puts the cases on a Dask cluster, ``results`` writes the parquet table and the summary
plot. The command line is ``strategist sweep``.
"""

from .runner import StudyReport, run_study
from .study import Case, Study, load_study, parse_study

__all__ = ["Case", "Study", "StudyReport", "load_study", "parse_study", "run_study"]
