"""Exceptions raised on bad input.

Every message names the input (a file, an argument, a value), what was wrong with it, and what to
do. The CLI prints the message of a :class:`VelvetError` and exits with status 2; anything else is a
bug and keeps its traceback.
"""


class VelvetError(Exception):
    """Base class of every error velvet raises on bad input."""


class DatasetError(VelvetError):
    """A recorded RGB-D dataset (or a file of one) is missing, malformed or implausible."""


class DatabaseError(VelvetError):
    """The model database is not ours, is too new, is locked by another writer, or lacks a record."""


class ConfigError(VelvetError, ValueError):
    """A configuration value or argument is out of its valid range."""


class AcquisitionError(VelvetError):
    """Marker detection or the marker graph cannot produce an answer for this input."""


class ReconstructionError(VelvetError):
    """TSDF fusion or meshing cannot produce a model for this input."""


class PlanningError(VelvetError):
    """The grasp planner cannot work on this object or configuration."""
