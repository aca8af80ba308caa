"""Recorded RGB-D data: the project's own format, readers that convert other layouts into it,
and (synth) the synthetic data generator."""

from .recorded import (
    DEPTH_PLAUSIBLE_RANGE_M,
    MarkerSpec,
    RecordedDataset,
    DatasetWriter,
    open_dataset,
    read_tum_trajectory,
    write_tum_trajectory,
)

__all__ = [
    "DEPTH_PLAUSIBLE_RANGE_M",
    "MarkerSpec",
    "RecordedDataset",
    "DatasetWriter",
    "open_dataset",
    "read_tum_trajectory",
    "write_tum_trajectory",
]
