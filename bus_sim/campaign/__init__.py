"""Campaigns: one scenario swept over fields (grids, seeded samples), a table of results.

``bess-hil sweep SPEC -o TABLE`` (bus_sim/cli/sweep_cmd.py) runs one: the campaign file
(:mod:`~bus_sim.campaign.spec`) names a base scenario, the fields to vary and the metrics to
keep; :mod:`~bus_sim.campaign.points` makes the points, each its own validated scenario and
seed; :mod:`~bus_sim.campaign.task` runs one (reference fixed step or the simulated bus);
:mod:`~bus_sim.campaign.executors` runs them here, on a process pool or on a Dask cluster;
:mod:`~bus_sim.campaign.runner` resumes and writes the table (:mod:`~bus_sim.campaign.table`);
:mod:`~bus_sim.campaign.maps` draws the heat maps of ``bess-hil report TABLE``. The format and
the shipped campaigns are in docs/campaigns.md.
"""

from __future__ import annotations

from bus_sim.campaign.points import Task, build_points
from bus_sim.campaign.runner import CampaignResult, run_campaign
from bus_sim.campaign.spec import CampaignSpec, load_spec

__all__ = ["CampaignResult", "CampaignSpec", "Task", "build_points", "load_spec", "run_campaign"]
