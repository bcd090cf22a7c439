"""Key specs: which stored arrays become which observation, e.g. ``state[:2]=agent_pos``.

A spec is ``SOURCE[=NAME]``; ``SOURCE`` is one stored key or several joined with ``+``
(concatenated along the feature axis, as Diffusion Policy builds its low-dim push-T input
from ``keypoint+state[:2]``), each with an optional slice of its last axis in Python's
syntax (``state[:2]``, ``joints[3]``, ``q[::2]``) or a list of its entries by position or by
the names the dataset gives them (``joints[0,3]``, ``observation.state[x,y]``: LeRobot's
``names`` in ``info.json``). ``NAME`` is the observation key the agent sees (``/`` nests it);
without it a single source keeps its own name.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

_TERM = re.compile(r"^(?P<key>[^\[\]=+]+?)(?:\[(?P<index>[^\]]*)\])?$")


@dataclass(frozen=True)
class Term:
    """One stored key and the part of its last axis taken (None: all of it): a slice, one
    position, or a tuple of positions and entry names (names until `resolve`)."""

    key: str
    index: slice | int | tuple[int | str, ...] | None = None

    def resolve(self, names: Sequence[str] | None, where: str) -> Term:
        """This term with entry names replaced by their positions in ``names`` (the stored
        key's entry names, None where the dataset names none).

        Raises:
            KeyError: For a name not in ``names`` (listing them), or any name when the
                dataset names no entries.
        """
        if not isinstance(self.index, tuple) or all(isinstance(i, int) for i in self.index):
            return self
        if names is None:
            raise KeyError(
                f"{where}: {self}: the dataset names no entries of {self.key!r}; select them by "
                "position, e.g. [0,2] or [:2]"
            )
        unknown = [i for i in self.index if isinstance(i, str) and i not in names]
        if unknown:
            raise KeyError(f"{where}: {self}: {self.key!r} has no entries {unknown}; its names "
                           f"are {list(names)}")  # fmt: skip
        return replace(self, index=tuple(names.index(i) if isinstance(i, str) else i
                                         for i in self.index))  # fmt: skip

    def take(self, value: np.ndarray) -> np.ndarray:
        """The selected part of ``value`` ``(T, ..., D)``; an int index keeps the axis.

        Raises:
            ValueError: If entry names were not resolved to positions (`resolve`).
        """
        if self.index is None:
            return value
        if isinstance(self.index, int):
            return value[..., self.index : self.index + 1 or None]
        if isinstance(self.index, tuple):
            if not all(isinstance(i, int) for i in self.index):
                raise ValueError(f"{self}: entry names must be resolved to positions first")
            return value[..., list(self.index)]
        return value[..., self.index]

    def __str__(self) -> str:
        if self.index is None:
            return self.key
        if isinstance(self.index, int):
            return f"{self.key}[{self.index}]"
        if isinstance(self.index, tuple):
            return f"{self.key}[{','.join(str(i) for i in self.index)}]"
        parts = [("" if p is None else str(p)) for p in (self.index.start, self.index.stop)]
        step = "" if self.index.step is None else f":{self.index.step}"
        return f"{self.key}[{parts[0]}:{parts[1]}{step}]"


@dataclass(frozen=True)
class KeySpec:
    """Observation ``name`` built from ``terms`` (concatenated along the last axis)."""

    name: str
    terms: tuple[Term, ...]

    @property
    def keys(self) -> list[str]:
        """The stored keys this spec reads."""
        return [term.key for term in self.terms]

    def __str__(self) -> str:
        return "+".join(str(t) for t in self.terms) + f"={self.name}"


def _index(text: str, spec: str) -> slice | int | tuple[int | str, ...]:
    """``"3"`` -> 3, ``":2"`` -> a slice, ``"x,y"`` / ``"0,3"`` / ``"x"`` -> a tuple."""
    bad = ValueError(
        f"key spec {spec!r}: {text!r} is not an index or slice like [:2], [3] or [1:7:2], "
        "nor a list like [0,3] or [x,y] (entry names)"
    )
    if ":" in text:
        parts = [p.strip() for p in text.split(":")]
        try:
            if len(parts) > 3:
                raise ValueError
            return slice(*(int(p) if p else None for p in parts))
        except ValueError:
            raise bad from None
    entries = [p.strip() for p in text.split(",")]
    if not all(entries):
        raise bad
    picked = tuple(int(p) if p.lstrip("-").isdigit() else p for p in entries)
    return picked[0] if len(picked) == 1 and isinstance(picked[0], int) else picked


def parse_key_spec(spec: str) -> KeySpec:
    """``"state[:2]=agent_pos"`` -> `KeySpec`; see the module docstring for the syntax.

    Raises:
        ValueError: For a malformed spec, with what was expected.
    """
    source, sep, name = spec.partition("=")
    terms = []
    for text in source.split("+"):
        match = _TERM.match(text.strip())
        if match is None:
            raise ValueError(
                f"key spec {spec!r}: {text.strip()!r} is not KEY or KEY[slice]; expected e.g. "
                "'observation.state', 'state[:2]=agent_pos' or 'keypoint+state[:2]=obs'"
            )
        index = match["index"]
        terms.append(Term(match["key"].strip(), None if index is None else _index(index, spec)))
    name = name.strip()
    if sep and not name:
        raise ValueError(f"key spec {spec!r}: nothing after '='; expected e.g. 'img=pixels'")
    if not name:
        if len(terms) > 1:
            raise ValueError(
                f"key spec {spec!r} joins {len(terms)} keys: name the result, e.g. '{spec}=obs'"
            )
        name = terms[0].key
    return KeySpec(name, tuple(terms))


def parse_key_specs(specs: Iterable[str | KeySpec]) -> list[KeySpec]:
    """Parse each spec; two specs giving one name is an error."""
    parsed = [s if isinstance(s, KeySpec) else parse_key_spec(s) for s in specs]
    names = [s.name for s in parsed]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"key specs give the observation name(s) {repeated} more than once")
    return parsed
