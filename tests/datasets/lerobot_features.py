"""A LeRobot folder's frame parquet loaded as LeRobot 0.6.1 loads it: Hugging Face ``datasets``
with the ``Features`` it derives from ``meta/info.json``, without ``lerobot`` installed.

The rule LeRobot applies to each ``features`` entry: ``video`` columns are not in the parquet,
``image`` is ``datasets.Image()``, shape ``[1]`` a scalar ``Value`` of its dtype, a 1-D shape
a fixed-length sequence and 2-D .. 5-D shapes ``ArrayND``. A column whose stored type cannot be
cast to that (a one-element list where a scalar is declared) fails the load, as it fails in
``LeRobotDataset``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import datasets

_ARRAYS = {2: datasets.Array2D, 3: datasets.Array3D, 4: datasets.Array4D, 5: datasets.Array5D}


def hf_features(features: dict[str, dict[str, Any]]) -> datasets.Features:
    """``info.json``'s ``features`` -> the ``datasets.Features`` of the frame parquet."""
    out = {}
    for key, spec in features.items():
        dtype, shape = spec["dtype"], tuple(spec["shape"])
        if dtype == "video":
            continue
        if dtype == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(dtype)
        elif len(shape) == 1:
            out[key] = datasets.Sequence(datasets.Value(dtype), length=shape[0])
        elif len(shape) in _ARRAYS:
            out[key] = _ARRAYS[len(shape)](shape=shape, dtype=dtype)
        else:
            raise ValueError(f"{key}: LeRobot has no Hugging Face feature for shape {shape}")
    return datasets.Features(out)


def load_frames(folder: Path, cache_dir: Path) -> datasets.Dataset:
    """Every ``data/*/*.parquet`` of ``folder`` as one ``datasets.Dataset`` with those Features
    (``datasets``' Arrow cache in ``cache_dir``)."""
    info = json.loads((folder / "meta/info.json").read_text())
    paths = sorted(str(p) for p in (folder / "data").glob("*/*.parquet"))
    assert paths, f"{folder}: no data/*/*.parquet"
    features = hf_features(info["features"])
    return datasets.Dataset.from_parquet(paths, features=features, cache_dir=str(cache_dir))
