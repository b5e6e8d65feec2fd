"""Evaluation of a node's load profile D(t) (proportional power, 1/h; t in hours): the
profiles' semantics, in the scenario layer (the loader evaluates D_i(0) for ``rho0 = "auto"``;
the plant evaluates every node each tick with :class:`bus_sim.plant.loads.LoadSet`).

Semantics of each :class:`hil_scenarios.model.LoadProfile` kind:

constant          ``value`` at every t.
sine              ``offset + amplitude * sin(omega * t + phase)`` (omega in rad/h, phase in rad).
steps             ``values[k]`` applies from ``times[k]`` on (t >= times[k]), up to the next time;
                  before ``times[0]`` the first value ``values[0]`` applies. So ``times[0]``
                  may be 0 (or anything: it only marks the first change if later than 0).
piecewise_linear  linear interpolation between the ``points`` (t_h, value), the first value held
                  before the first point and the last held after the last (``np.interp``).
csv               as piecewise_linear, with the points read from the file by the loader.

:func:`evaluate` takes a scalar t (returns a float) or an array (returns an array of its shape).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hil_scenarios.model import LoadProfile


def piecewise(points: Sequence[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """(times, values) of a piecewise_linear or csv profile's points."""
    arr = np.asarray(points, dtype=float).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def _steps_at(times: np.ndarray, values: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    idx = np.searchsorted(times, t, side="right") - 1
    return values[np.clip(idx, 0, len(values) - 1)]


def check_finite(profile: LoadProfile, what: str = "load") -> None:
    """Raise ValueError if a number of ``profile`` is NaN or infinite (the loader refuses
    those in one line; a profile built in code is checked here, before any tick)."""
    numbers = [profile.value, profile.offset, profile.amplitude, profile.omega, profile.phase]
    numbers += [*profile.times, *profile.values, *(x for pt in profile.points for x in pt)]
    bad = [x for x in numbers if not np.isfinite(x)]
    if bad:
        raise ValueError(f"{what}: {profile.kind} profile holds {bad[0]}; numbers must be finite")


def evaluate(profile: LoadProfile, t: float | np.ndarray) -> float | np.ndarray:
    """D(t) of one profile; float for a scalar ``t``, an array of t's shape otherwise."""
    scalar = np.ndim(t) == 0
    tt = np.asarray(t, dtype=float)
    kind = profile.kind
    if kind == "constant":
        out = np.full(tt.shape, float(profile.value))
    elif kind == "sine":
        out = profile.offset + profile.amplitude * np.sin(profile.omega * tt + profile.phase)
    elif kind == "steps":
        out = _steps_at(
            np.asarray(profile.times, dtype=float), np.asarray(profile.values, dtype=float), tt
        )
    elif kind in ("piecewise_linear", "csv"):
        xs, ys = piecewise(profile.points)
        out = np.interp(tt, xs, ys)
    else:
        raise ValueError(f"unknown load kind {kind!r}")
    return float(out) if scalar else np.asarray(out, dtype=float)
