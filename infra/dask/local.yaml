# A LocalCluster on this machine (what `planetcal run` uses without --cluster).
kind: local
cluster:
  n_workers: 2
  threads_per_worker: 1
  processes: true
  dashboard_address: ":0"
