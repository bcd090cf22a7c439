"""Import the optional packages the dataset readers need, with the install line on failure."""

from __future__ import annotations

import importlib
from types import ModuleType

#: The ``datasets`` extra's packages by import name: the pip name and what needs it.
_PACKAGES = {
    "pyarrow": ("pyarrow", "LeRobot parquet frames"),
    "av": ("av", "LeRobot mp4 video (PyAV)"),
    "zarr": ("zarr", "Diffusion Policy zarr replay buffers"),
}


def require(name: str) -> ModuleType:
    """``import name``, or an ImportError naming the extra that installs it.

    Raises:
        ImportError: ``pip install cot-gym[datasets]`` (or the package alone) installs it.
    """
    try:
        return importlib.import_module(name)
    except ImportError as err:
        package, purpose = _PACKAGES.get(name.split(".")[0], (name, "this dataset format"))
        raise ImportError(
            f"reading {purpose} needs the {package!r} package ({err}); install it with "
            f"`pip install cot-gym[datasets]` (or `pip install {package}`)"
        ) from None
