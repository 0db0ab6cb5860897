"""The MCAP run-file format (schema version 2; version 1 files are read too): see `schema`,
`writer`, `reader`."""

from evalharness.record.reader import Run, read_run
from evalharness.record.writer import RunWriter, copy_run

__all__ = ["Run", "RunWriter", "copy_run", "read_run"]
