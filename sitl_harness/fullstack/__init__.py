"""`swarmlink sim`: full-stack swarm runs (scenario, process supervision, autopilot launchers,
run outputs, live view, truth log, report, command line)."""
