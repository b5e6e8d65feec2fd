"""The simulator core: one tick engine, two clocks, faults as a bus layer.

Layers (each imports only the ones below it)::

    bus_sim/cli/        the command line: parses, calls a runner, prints (the only printing)
    bus_sim/runners/    compose {in-process, processes} x {lockstep, real time}; return a result
    bus_sim/core/       engine.py (plant, loads, faults, frame accounting, log), lockstep.py and
                        realtime.py (the clocks), faultbus.py (faults as a python-can bus
                        wrapper), liveness.py, bootup.py, result.py
    logs and analysis   bus_sim/runlog.py, mcap_can.py, log_trace.py, metrics.py, report.py, ...
    plant and nodes     bus_sim/plant.py, loads.py, faults.py; bms_node/

Any python-can bus plugs in: one per node (wrapped in its fault layer) and one for the simulator.
"""
