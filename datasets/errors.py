"""Errors of dataset folders and files (layouts, CSV tables, KITTI sequences)."""

from model.errors import RprError


class DatasetError(RprError):
    """A dataset folder or file that does not follow the expected layout."""

    code = "dataset"
