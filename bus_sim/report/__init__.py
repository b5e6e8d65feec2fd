"""Run reports (``bess-hil report``): the paper's figures and a Markdown/HTML summary
(:mod:`.figures`), the figures of event-triggered Est (:mod:`.event`); on matplotlib.

May import: :mod:`bus_sim.analysis` (metrics) and the layers below it (:mod:`bus_sim.logs`
for the traces), ``hil_scenarios``; not the campaigns or the command line.
"""
