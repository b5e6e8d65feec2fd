"""Shipped parameter sets of the Thevenin plant (:mod:`hil_scenarios.plant_thevenin`), per cell.

``ecm_example``
    Source: PyBaMM's equivalent-circuit example parameter set ``ECM_Example`` (the data files
    ``ecm_example_ocv.csv``, ``ecm_example_r0.csv``, ``ecm_example_r1.csv``,
    ``ecm_example_c1.csv`` of pybamm 26.10.1.1, ``pybamm/input/parameters/ecm/``), which its
    authors describe as a demonstration cell, not a particular product: capacity 100 Ah,
    cut-off voltages 3.2 V and 4.2 V, one RC branch, DCIR 1 mOhm at 25 degC and SoC 0.5
    (R0 40 % of it, R1 60 %, tau1 = R1 C1 = 30 s), quadratic in SoC.

    PyBaMM's R0, R1 and C1 are tables over (temperature, current, SoC). Written here as
    functions of SoC only: their values at 25 degC (PyBaMM's linear interpolation between its
    20 degC and 30 degC rows, the mean of the two) and at a current of 100 A (1 C); the
    current dependence (+0.01 mOhm per 100 A on the DCIR, about 2 %) is dropped. The OCV
    table is PyBaMM's at SoC 0, 0.05, ..., 1 (it holds the points of that grid). Values
    rounded to 6 significant digits (OCV to 1 uV).

    Not PyBaMM's, bess-hil's own choices, stated here: the nominal cell voltage 3.7 V (from
    which a pack's V_nom = n_series x 3.7 V unless a scenario gives ``v_nom``), the current
    limit 3 C (300 A per cell), unit coulombic efficiency on charge (PyBaMM's ECM has none).
"""

from __future__ import annotations

from typing import Any

#: SoC grid of the ``ecm_example`` tables.
_SOC = tuple(round(0.05 * k, 2) for k in range(21))

ECM_EXAMPLE: dict[str, Any] = {
    "temperature_c": 25.0,
    "capacity_ah": 100.0,
    "v_cell_nom": 3.7,
    "v_min": 3.2,
    "v_max": 4.2,
    "i_max": 300.0,
    "eta_charge": 1.0,
    "ocv": {
        "soc": list(_SOC),
        "values": [
            3.2,
            3.447387,
            3.493689,
            3.53625,
            3.5755,
            3.604768,
            3.6254,
            3.642472,
            3.65459,
            3.669629,
            3.696514,
            3.727524,
            3.768081,
            3.813055,
            3.85442,
            3.893167,
            3.936901,
            3.989066,
            4.045675,
            4.104036,
            4.187,
        ],
    },  # fmt: skip
    "r0": {
        "soc": list(_SOC),
        "values": [
            0.000525962,
            0.000502901,
            0.000482267,
            0.000464061,
            0.000448282,
            0.000434931,
            0.000424007,
            0.00041551,
            0.000409442,
            0.0004058,
            0.000404587,
            0.0004058,
            0.000409442,
            0.00041551,
            0.000424007,
            0.000434931,
            0.000448282,
            0.000464061,
            0.000482267,
            0.000502901,
            0.000525962,
        ],
    },  # fmt: skip
    "rc": [
        {
            "r": {
                "soc": list(_SOC),
                "values": [
                    0.000788944,
                    0.000754352,
                    0.000723401,
                    0.000696091,
                    0.000672423,
                    0.000652396,
                    0.00063601,
                    0.000623266,
                    0.000614162,
                    0.0006087,
                    0.00060688,
                    0.0006087,
                    0.000614162,
                    0.000623266,
                    0.00063601,
                    0.000652396,
                    0.000672423,
                    0.000696091,
                    0.000723401,
                    0.000754352,
                    0.000788944,
                ],
            },
            "c": {
                "soc": list(_SOC),
                "values": [
                    38726.4,
                    40502.2,
                    42235.1,
                    43892.1,
                    45437.1,
                    46831.9,
                    48038.4,
                    49020.7,
                    49747.3,
                    50193.7,
                    50344.3,
                    50193.7,
                    49747.3,
                    49020.7,
                    48038.4,
                    46831.9,
                    45437.1,
                    43892.1,
                    42235.1,
                    40502.2,
                    38726.4,
                ],
            },
        }
    ],  # fmt: skip
}

#: Parameter sets by name.
SETS: dict[str, dict[str, Any]] = {"ecm_example": ECM_EXAMPLE}
