"""Kinds that plug into a scenario declare their parameters here, in the scenario layer.

A part of a run that comes in kinds (fault kinds today: :data:`hil_scenarios.faults.KINDS`;
later plant models or estimators) has one :class:`Registry`. Each kind registers a declaration
that names it and states its parameters (their names, types, defaults and ranges, and how a
table row becomes them), so the loader validates a scenario against the declarations without
importing the part that implements the kind (bus_sim): the simulator only reads the parsed,
typed values.

    FAULTS = Registry("fault kind")
    FAULTS.register(FaultKind("frame_loss", FrameLoss, parse_frame_loss))
    FAULTS["frame_loss"].param_names  # ("rate", "seed")
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Generic, Protocol, TypeVar


class Declaration(Protocol):
    """What a registered kind declares: at least its name."""

    @property
    def name(self) -> str: ...


D = TypeVar("D", bound=Declaration)


class Registry(Generic[D]):
    """The kinds of one pluggable part by name, in registration order (``what`` names a kind
    in messages, e.g. "fault kind")."""

    def __init__(self, what: str) -> None:
        self.what = what
        self._kinds: dict[str, D] = {}

    def register(self, decl: D) -> D:
        """Add ``decl`` under its name (ValueError when the name is taken); returns it."""
        if decl.name in self._kinds:
            raise ValueError(f"{self.what} {decl.name!r} is registered already")
        self._kinds[decl.name] = decl
        return decl

    def names(self) -> tuple[str, ...]:
        return tuple(self._kinds)

    def get(self, name: str) -> D | None:
        return self._kinds.get(name)

    def __getitem__(self, name: str) -> D:
        return self._kinds[name]

    def __contains__(self, name: object) -> bool:
        return name in self._kinds

    def __iter__(self) -> Iterator[str]:
        return iter(self._kinds)

    def __len__(self) -> int:
        return len(self._kinds)

    def values(self) -> tuple[D, ...]:
        return tuple(self._kinds.values())
