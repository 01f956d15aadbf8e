# dask-kubernetes operator (pip install dask-kubernetes; the operator must be installed in
# the cluster: helm install dask-operator dask/dask-kubernetes-operator).
# Workers run the image built from infra/Dockerfile.worker; the artifact store must be an
# object store all pods reach (planetcal run --store s3://bucket/planetcal).
kind: kubernetes
cluster:
  name: planetcal
  image: ${PLANETCAL_WORKER_IMAGE}
  n_workers: 4
  resources:
    requests: {cpu: "2", memory: 8Gi}
    limits: {cpu: "2", memory: 8Gi}
  env:
    PLANETCAL_CACHE: /tmp/planetcal-cache
    OMP_NUM_THREADS: "2"
adapt: {minimum: 1, maximum: 100}
