"""Watching a run while it runs: a live Foxglove view and a terminal monitor.

One job per module:

- :mod:`~bus_sim.live.address`: ``--live [HOST:]PORT``, parsed;
- :mod:`~bus_sim.live.server`: :class:`LiveServer`, the Foxglove WebSocket server of one run
  (``foxglove-sdk``, its own context), fed by the run log's tap (bus_sim/mcaplog/tap.py);
- :mod:`~bus_sim.live.pacing`: between ticks, the simulated time broadcast and a lockstep
  run paced to ``--time-scale``;
- :mod:`~bus_sim.live.replay_feed`: ``replay --live``, a log served as it is replayed;
- the command line's options and checks, one server per command, are in bus_sim/cli/live_opts.py;
- :mod:`~bus_sim.live.monitor_model`: ``bess-hil monitor``'s table, from frames (no UI);
- :mod:`~bus_sim.live.monitor_source`: where the monitor's frames come from (a bus, a log);
- :mod:`~bus_sim.live.monitor_app`: the monitor's terminal UI (``textual``).

The optional packages (``foxglove-sdk``, ``textual``: the ``live`` and ``monitor`` extras) are
imported only by the command that needs them, with one line naming what to install.
"""
