# Prefect deployment of the nightly recalibration, for a Prefect server with a work pool.
#
#   prefect server start                                    # or use Prefect Cloud
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create planetcal-pool --type process  # or --type kubernetes/docker
#   cd <repo> && prefect deploy --prefect-file infra/prefect/prefect.yaml --all
#   prefect worker start --pool planetcal-pool
#
# The flow fans out over Dask inside each flow run: the PLANETCAL_DASK_* variables below
# pick the cluster (an existing scheduler, or a spec from infra/dask/); the artifact store
# must be reachable by every Dask worker (an object store URL at scale).
name: planetcal
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $PLANETCAL_REPO }}"

deployments:
  - name: nightly-recalibration
    description: Recalibrate the cameras that are due and ingest into the DuckDB catalog.
    entrypoint: flows/recalibrate.py:recalibrate
    tags: [planetcal]
    parameters:
      catalog: "{{ $PLANETCAL_CATALOG }}"
      db: "{{ $PLANETCAL_DB }}"
      store: "{{ $PLANETCAL_STORE }}"
      max_age_days: 90
      retry_after_hours: 24
      site_retries: 1
    schedules:
      - cron: "0 3 * * *"
        timezone: UTC
        active: true
    concurrency_limit: 1   # one run at a time: runs share the database and the store
    work_pool:
      name: planetcal-pool
      work_queue_name: default
      job_variables:
        env:
          PLANETCAL_DASK_CLUSTER: "{{ $PLANETCAL_DASK_CLUSTER }}"   # e.g. kubernetes, slurm
          PLANETCAL_DASK_ADDRESS: "{{ $PLANETCAL_DASK_ADDRESS }}"   # or tcp://scheduler:8786
          PLANETCAL_DASK_WORKERS: "4"
