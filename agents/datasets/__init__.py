"""Readers of the demonstration formats robot learning uses, beside Minari.

`open_dataset` recognises LeRobot (v3.0, v2.x), robomimic / MimicGen HDF5 and Diffusion
Policy zarr replay buffers from their files and yields episodes as `learn` takes them;
`write_lerobot` writes episodes as a LeRobot v3.0 folder. A malformed file is a
`DatasetFormatError` naming it and what is wrong. pyarrow, PyAV and zarr come with
``pip install cot-gym[datasets]``.
"""

from agents.datasets.errors import DatasetFormatError
from agents.datasets.keys import KeySpec, parse_key_spec
from agents.datasets.source import FORMATS, DatasetSource, detect_format, open_dataset

__all__ = [
    "FORMATS",
    "DatasetFormatError",
    "DatasetSource",
    "KeySpec",
    "detect_format",
    "open_dataset",
    "parse_key_spec",
]
