# SLURM through dask-jobqueue (pip install dask-jobqueue). Each job runs `processes` Dask
# workers sharing `cores` (here 2 workers x 2 threads: 4 sites at a time per job); the artifact store must be on a shared file system or an
# object store (planetcal run --store /shared/planetcal-store).
kind: slurm
cluster:
  queue: ${SLURM_QUEUE}
  account: ${SLURM_ACCOUNT}
  cores: 4
  processes: 2
  memory: 16GB
  walltime: "04:00:00"
  job_extra_directives: ["--exclusive=user"]
  local_directory: /tmp
adapt: {minimum: 1, maximum: 100}
