"""What a plant model says of one sub-step (:class:`PlantOutput`), the same for every model."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PlantOutput:
    """One sub-step of the plant, per BESS: ``soc`` at its start (fraction), the pack's
    terminal ``voltage`` (V), ``ocv`` (V) and ``current`` (A, positive on discharge), the
    power ``delivered`` at the terminals (proportional, 1/h), and ``limits``: reason -> mask
    of the BESSs a limit acted on (``a2``/``a1``: the converter's SoC cut-offs; ``no_root``,
    ``v_min``, ``v_max``, ``i_max``: the pack derated). The ideal plant has no voltage or
    current (None)."""

    soc: np.ndarray
    delivered: np.ndarray
    limits: dict[str, np.ndarray] = field(default_factory=dict)
    voltage: np.ndarray | None = None
    ocv: np.ndarray | None = None
    current: np.ndarray | None = None
