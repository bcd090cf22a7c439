"""The error every reader raises for a dataset whose files break their layout's rules."""


class DatasetFormatError(ValueError):
    """A malformed dataset: the message names the file and what is wrong in it (expected vs
    found), e.g. rows missing from a parquet, a truncated HDF5 file or a corrupt info.json.

    A ValueError, so code that caught the readers' earlier ValueErrors still catches it.
    """
