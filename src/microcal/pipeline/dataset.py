"""A dataset opened once for a job: the manifest read once and the target of
every image resolved once (one target object per distinct target name).

Examples
--------
>>> open_dataset("/nonexistent")
Traceback (most recent call last):
...
microcal.errors.InputError: /nonexistent: dataset folder not found
"""

from __future__ import annotations

import json

from dataclasses import dataclass, field
from pathlib import Path

from microcal.errors import InputError
from microcal.io import Dataset, ImageRecord, load_dataset
from microcal.targets import load_target

__all__ = ["OpenDataset", "open_dataset"]


@dataclass(frozen=True)
class OpenDataset:
    """A loaded manifest and its resolved targets.

    Attributes
    ----------
    dataset : microcal.io.Dataset
        The manifest as read once.
    targets : dict
        Target name (as written in the manifest) -> target object, filled on
        first use, so each distinct target is built once per job.
    """

    dataset: Dataset
    targets: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def root(self) -> Path:
        return self.dataset.root

    @property
    def images(self) -> list[ImageRecord]:
        return self.dataset.images

    @property
    def image_size(self) -> tuple[int, int] | None:
        return self.dataset.image_size

    @property
    def manifest(self) -> dict:
        return self.dataset.manifest

    def by_role(self, role: str) -> list[ImageRecord]:
        """Images with the given role, in manifest order."""
        return self.dataset.by_role(role)

    def target_of(self, record: ImageRecord):
        """The target of an image (its own, else the dataset's), built once.

        Raises
        ------
        InputError
            Neither the image nor the dataset names a target, or the name is
            not a built-in target or a readable target file.
        """
        spec = record.target or self.dataset.target
        if spec is None:
            raise InputError(f"{self.root / 'dataset.json'}: image {record.name!r} has no target "
                             "and the dataset names none")
        key = spec if isinstance(spec, str) else json.dumps(spec, sort_keys=True, default=str)
        if key not in self.targets:
            self.targets[key] = load_target(spec, base=self.root)
        return self.targets[key]


def open_dataset(dataset) -> OpenDataset:
    """Open a dataset folder (or wrap an already loaded one) for a job.

    Parameters
    ----------
    dataset : path, microcal.io.Dataset or OpenDataset
        An :class:`OpenDataset` is returned as it is, so functions can take
        either and the manifest is still read once per job.
    """
    if isinstance(dataset, OpenDataset):
        return dataset
    if isinstance(dataset, Dataset):
        return OpenDataset(dataset)
    return OpenDataset(load_dataset(dataset))
