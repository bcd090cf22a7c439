"""The error every reader raises for a dataset whose files break their layout's rules."""

from collections.abc import Sequence


class DatasetFormatError(ValueError):
    """A malformed dataset: the message names the file and what is wrong in it (expected vs
    found), e.g. rows missing from a parquet, a truncated HDF5 file or a corrupt info.json.

    A ValueError, so code that caught the readers' earlier ValueErrors still catches it.
    """


def few(values: Sequence[object], limit: int = 5) -> str:
    """``1, 3, 5, ... (12 in all)``: the first of many values, for a message."""
    shown = ", ".join(str(v) for v in values[:limit])
    return shown if len(values) <= limit else f"{shown}, ... ({len(values)} in all)"
