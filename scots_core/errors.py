"""Typed errors for data entering the system.

Every error names the offending key (or the file) and the problem, so the service can turn it into a
4xx whose message a user can act on without reading a traceback.
"""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset file or array set that does not follow OGBench's npz format."""

    def __init__(self, key: str | None, problem: str, source: str = "dataset") -> None:
        self.key = key
        self.problem = problem
        self.source = source
        where = f"key '{key}'" if key is not None else "file"
        super().__init__(f"{source}: {where}: {problem}")


class CorruptFileError(DatasetError):
    """Not a readable npz archive (truncated, empty, not a zip, pickled objects)."""


class MissingKeyError(DatasetError):
    """A required array is absent."""


class UnexpectedKeyError(DatasetError):
    """An array the format does not define is present."""


class ShapeError(DatasetError):
    """An array has the wrong number of dimensions or a length that disagrees with the others."""


class DtypeError(DatasetError):
    """An array has a dtype the format does not allow."""


class NonFiniteError(DatasetError):
    """An array holds NaN or +-inf."""


class EmptyDatasetError(DatasetError):
    """The dataset has no rows, or no complete episode."""


class EpisodeBoundaryError(DatasetError):
    """`terminals` does not split the rows into episodes of at least two rows each."""


class UnknownNameError(ValueError):
    """A dataset or environment name that no backend knows."""


class ExpertError(ValueError):
    """An expert weights file that is missing, not an npz of weights, or of shapes the robot cannot use."""
