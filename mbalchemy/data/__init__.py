"""Trajectory data: on-device generation by episode index, and shards on disk."""

from mbalchemy.data.files import FileDataset, export, from_arrays, to_arrays
from mbalchemy.data.trajectories import (
    INFINITE_RANGE, TRAIN, VALIDATION, DatasetSpec, Trajectories, generate, train_batch,
    train_indices, validation_batch)

__all__ = [
    "DatasetSpec", "FileDataset", "INFINITE_RANGE", "TRAIN", "Trajectories", "VALIDATION", "export",
    "from_arrays", "generate", "to_arrays", "train_batch", "train_indices", "validation_batch",
]
