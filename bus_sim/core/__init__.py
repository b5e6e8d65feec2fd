"""The simulator core: one tick engine, two clocks, faults as a bus layer.

engine.py (plant, loads, faults, frame accounting, log), lockstep.py, wireclock.py and
realtime.py (the clocks) with their one run loop (drive.py), faultbus.py (faults as a python-can
bus wrapper), liveness.py, bootup.py, nmt_master.py, result.py.

The layer above :mod:`bus_sim.plant`, :mod:`bus_sim.faults`, :mod:`bus_sim.logs` and
:mod:`bus_sim.reference` (it may import those and the layers below them) and below
:mod:`bus_sim.runners` and :mod:`bus_sim.analysis` (docs/DESIGN.md section 3).

Any python-can bus plugs in: one per node (wrapped in its fault layer) and one for the simulator.
"""
