"""Errors that name the file (or table, or token) and what is wrong with it."""

from __future__ import annotations

from pathlib import Path


class LiraFusionError(Exception):
    """Base class of the errors this package raises on bad input."""


class DataFileError(LiraFusionError):
    """A point file or table that cannot be used: missing, truncated, corrupt."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class DatasetError(LiraFusionError):
    """A dataset folder or a token in it that cannot be used."""


class ConfigError(LiraFusionError, ValueError):
    """A configuration value out of range; the message names the field. A ValueError for older callers."""


class CheckpointError(LiraFusionError, ValueError):
    """A checkpoint whose weights do not fit its config or are unusable; names the tensors. A ValueError for older callers."""


class RunFolderError(LiraFusionError):
    """A training run folder that cannot be used as asked (it holds another model, or a foreign state file)."""
