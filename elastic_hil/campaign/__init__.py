"""Campaigns (``configs/campaigns/*.yaml``): one base scenario, axes to vary, hundreds of lock-step runs
on a Dask ``distributed`` cluster, one table, one report with robustness maps.

  schema     the campaign file: the ``Campaign``, its loading and validation, the axes, the runs
  scenario   one run's scenario, bus faults and plant from the base scenario and the run's parameters
  execute    one run and its figures of merit, the cluster, the submit/gather loop, ``run_campaign``
  store      the results on disk (one folder per run, resume), the MCAPs kept, ``results.csv``
  report     ``report.md`` and its robustness maps

The file's schema and the axes are described in ``elastic_hil.campaign.schema``.
"""

from __future__ import annotations

from elastic_hil.campaign.schema import (AXES, CAMPAIGNS, CONFIGS, CONTROLLER_KEYS, DISTRIBUTIONS, GAIN_KEYS,
                                         NUMBER_AXES, SCALE_AXES, TOP, Campaign, campaign_from_mapping,
                                         check_axis_value, expand_runs, is_scenario_axis, load_campaign)
from elastic_hil.campaign.scenario import (PAYLOAD_FRAME, SENSOR_FRAMES, build_scenario, bus_faults,
                                           gateway_gains_check, plant_description, run_key, run_spec,
                                           scenario_mapping)
from elastic_hil.campaign.store import McapKeeper, ResultStore, write_table
from elastic_hil.campaign.report import plot_heat_map, plot_line_map, write_report
from elastic_hil.campaign.execute import (CampaignOutcome, execute_run, figures_of_merit, gather_runs, joint_errors,
                                          local_cluster, run_campaign, submit_runs)

__all__ = [
    # schema
    "AXES", "CAMPAIGNS", "CONFIGS", "CONTROLLER_KEYS", "DISTRIBUTIONS", "GAIN_KEYS", "NUMBER_AXES", "SCALE_AXES",
    "TOP", "Campaign", "campaign_from_mapping", "check_axis_value", "expand_runs", "is_scenario_axis",
    "load_campaign",
    # scenario
    "PAYLOAD_FRAME", "SENSOR_FRAMES", "build_scenario", "bus_faults", "gateway_gains_check", "plant_description",
    "run_key", "run_spec", "scenario_mapping",
    # store
    "McapKeeper", "ResultStore", "write_table",
    # report
    "plot_heat_map", "plot_line_map", "write_report",
    # execute
    "CampaignOutcome", "execute_run", "figures_of_merit", "gather_runs", "joint_errors", "local_cluster",
    "run_campaign", "submit_runs",
]
