"""Batch work on Dask distributed: many independent fits, each written as it finishes.

:mod:`.core` runs named tasks on a local or existing Dask cluster, resumably;
:mod:`.sbc` is simulation-based calibration of any spec on any design built on it.
"""

from bayes_rheo.batch.core import BatchReport, Task, execute, read_record, run

__all__ = ["BatchReport", "Task", "execute", "read_record", "run"]
