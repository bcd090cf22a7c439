"""Key specs: which stored arrays become which observation, e.g. ``state[:2]=agent_pos``.

A spec is ``SOURCE[=NAME]``; ``SOURCE`` is one stored key or several joined with ``+``
(concatenated along the feature axis, as Diffusion Policy builds its low-dim push-T input
from ``keypoint+state[:2]``), each with an optional slice of its last axis in Python's
syntax (``state[:2]``, ``joints[3]``, ``q[::2]``). ``NAME`` is the observation key the agent
sees (``/`` nests it); without it a single source keeps its own name.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

_TERM = re.compile(r"^(?P<key>[^\[\]=+]+?)(?:\[(?P<index>[^\]]*)\])?$")


@dataclass(frozen=True)
class Term:
    """One stored key and the part of its last axis taken (None: all of it)."""

    key: str
    index: slice | int | None = None

    def take(self, value: np.ndarray) -> np.ndarray:
        """The selected part of ``value`` ``(T, ..., D)``; an int index keeps the axis."""
        if self.index is None:
            return value
        if isinstance(self.index, int):
            return value[..., self.index : self.index + 1 or None]
        return value[..., self.index]

    def __str__(self) -> str:
        if self.index is None:
            return self.key
        if isinstance(self.index, int):
            return f"{self.key}[{self.index}]"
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


def _index(text: str, spec: str) -> slice | int:
    parts = [p.strip() for p in text.split(":")]
    try:
        if len(parts) == 1:
            return int(parts[0])
        if len(parts) > 3:
            raise ValueError
        return slice(*(int(p) if p else None for p in parts))
    except ValueError:
        raise ValueError(
            f"key spec {spec!r}: {text!r} is not an index or slice like [:2], [3] or [1:7:2]"
        ) from None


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
