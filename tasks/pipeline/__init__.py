"""Pipeline: running the stages for cameras and sites.

Owns calibrating one camera in a site model, the per-site job a worker runs (in a
child process with its own time limit), grouping cameras into sites, the plan and
cost estimate of a run, the content-addressed artifact store, and stage profiling.
Prefect is not used here: ``planetcal.flows`` orchestrates these functions.
"""
