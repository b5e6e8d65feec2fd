"""Evaluation of the nodes' load profiles D_i(t) (proportional power, 1/h; t in hours).

The semantics of each :class:`hil_scenarios.model.LoadProfile` kind are written once, in
:mod:`hil_scenarios.loads`.

:func:`evaluate` (of one profile, in the scenario layer: :mod:`hil_scenarios.loads`) takes a
scalar t (returns a float) or an array (returns an array of its shape). :class:`LoadSet`
evaluates every node at once for a scalar t, as the plant does every tick.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hil_scenarios.loads import check_finite, evaluate, piecewise
from hil_scenarios.model import LoadProfile, NodeSpec

__all__ = ["LoadSet", "check_finite", "evaluate"]


class LoadSet:
    """All nodes' loads, evaluated together: ``LoadSet(nodes)(t) -> ndarray shape (n,)``.

    Constant and sine profiles are evaluated as one numpy expression over all nodes; only
    steps and piecewise/csv profiles cost a small per-node ``searchsorted`` / ``interp``.
    The order of the result is the order of ``nodes``.
    """

    def __init__(self, nodes: Sequence[NodeSpec] | Sequence[LoadProfile]) -> None:
        profiles = [n.load if isinstance(n, NodeSpec) else n for n in nodes]
        for k, p in enumerate(profiles):
            check_finite(p, f"load of node {k}")
        self.profiles: tuple[LoadProfile, ...] = tuple(profiles)
        self.n = len(profiles)
        # constant and sine share one formula: offset + amplitude * sin(omega t + phase)
        smooth = [k for k, p in enumerate(profiles) if p.kind in ("constant", "sine")]
        self._smooth = np.asarray(smooth, dtype=np.intp)
        self._offset = np.array(
            [p.value if p.kind == "constant" else p.offset for p in (profiles[k] for k in smooth)],
            dtype=float,
        )
        self._amp = np.array(
            [p.amplitude if p.kind == "sine" else 0.0 for p in (profiles[k] for k in smooth)],
            dtype=float,
        )
        self._omega = np.array([profiles[k].omega for k in smooth], dtype=float)
        self._phase = np.array([profiles[k].phase for k in smooth], dtype=float)
        self._all_smooth = len(smooth) == self.n
        self._steps: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._interp: list[tuple[int, np.ndarray, np.ndarray]] = []
        for k, p in enumerate(profiles):
            if p.kind == "steps":
                self._steps.append(
                    (k, np.asarray(p.times, dtype=float), np.asarray(p.values, dtype=float))
                )
            elif p.kind in ("piecewise_linear", "csv"):
                self._interp.append((k, *piecewise(p.points)))
            elif p.kind not in ("constant", "sine"):
                raise ValueError(f"unknown load kind {p.kind!r}")

    def __len__(self) -> int:
        return self.n

    def __call__(self, t: float) -> np.ndarray:
        """D_i(t) of every node, shape (n,), for a scalar t in hours."""
        smooth = self._offset + self._amp * np.sin(self._omega * t + self._phase)
        if self._all_smooth:
            return smooth
        out = np.empty(self.n)
        out[self._smooth] = smooth
        for k, times, values in self._steps:
            i = int(np.searchsorted(times, t, side="right")) - 1
            out[k] = values[i if i > 0 else 0]
        for k, xs, ys in self._interp:
            out[k] = np.interp(t, xs, ys)
        return out

    def evaluate_many(self, t: np.ndarray) -> np.ndarray:
        """D_i at many times: shape (len(t), n)."""
        tt = np.asarray(t, dtype=float).reshape(-1)
        if self.n == 0:
            return np.zeros((tt.shape[0], 0))
        return np.stack([np.asarray(evaluate(p, tt)) for p in self.profiles], axis=1).reshape(
            tt.shape[0], self.n
        )

    def discontinuities(self) -> list[tuple[int, float]]:
        """(node index, t_h) of every step change, for integrators that must stop there."""
        out = []
        for k, times, values in self._steps:
            for j in range(1, len(times)):
                if values[j] != values[j - 1]:
                    out.append((k, float(times[j])))
        return sorted(out, key=lambda e: (e[1], e[0]))
