"""The operator's side of swarmlink: `swarmlink ground`.

A plain MAVLink client of many vehicles: it discovers every vehicle and its companion (component
191) by system/component id, shows them in a live table and a Foxglove view, records everything
it sees to one MCAP, sends pause/resume and parameter sets to companions, and evaluates a
recorded flight (`swarmlink ground report`) with the evaluation metrics the simulator uses
(`ground.metrics`, shared: sitl_harness imports them from here).
"""
