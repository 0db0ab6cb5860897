"""The MCAP run-file format (schema version 1): see `schema`, `writer`, `reader`."""

from evalharness.record.reader import Run, read_run
from evalharness.record.writer import RunWriter, copy_run

__all__ = ["Run", "RunWriter", "copy_run", "read_run"]
