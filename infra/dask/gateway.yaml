# dask-gateway (pip install dask-gateway). Cluster options depend on the gateway's
# configuration; image and worker sizes are the usual ones.
kind: gateway
cluster:
  address: ${DASK_GATEWAY_ADDRESS}
  proxy_address: ${DASK_GATEWAY_PROXY_ADDRESS}
  cluster_options:
    image: ${PLANETCAL_WORKER_IMAGE}
    worker_cores: 2
    worker_memory: 8
adapt: {minimum: 1, maximum: 100}
