# depfusion on one or more docker hosts: a dask scheduler, N single-threaded workers and a
# shared named volume for scenes and stores, mounted at /data in every container.
#
#   docker compose -f deploy/compose.yaml up -d --build            # scheduler + 2 workers
#   docker compose -f deploy/compose.yaml up -d --scale worker=4   # more workers
#   docker compose -f deploy/compose.yaml run --rm submit          # the example job (templeRing)
#   open http://127.0.0.1:8787                                     # the dask dashboard
#   docker compose -f deploy/compose.yaml down                     # stop (the volume stays)
#
# Only the dashboard is published, and only on the host's loopback. The scheduler port
# 8786 stays on the compose network. For TLS add deploy/compose.tls.yaml (deploy/README.md).
name: depfusion

x-image: &image
  image: depfusion:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile

services:
  scheduler:
    <<: *image
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - "127.0.0.1:8787:8787"
    restart: unless-stopped

  worker:
    <<: *image
    # One thread per process: the visibility tasks (PyMaxflow) hold the GIL.
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--memory-limit", "4GiB"]
    depends_on: [scheduler]
    volumes:
      - stores:/data
    deploy:
      replicas: 2
    restart: unless-stopped

  # The example job: import the bundled templeRing views, match them, fuse on the cluster.
  # Started by `docker compose run --rm submit`, not by `up` (profile "submit").
  submit:
    <<: *image
    profiles: ["submit"]
    depends_on: [scheduler]
    volumes:
      - stores:/data
      - ../scenes:/scenes:ro
    command:
      - sh
      - -c
      - >-
        depfusion import middlebury /scenes/templeRing/templeR_par.txt --images /scenes/templeRing
        --out /data/templeRing --overwrite &&
        depfusion match /data/templeRing &&
        depfusion run /data/templeRing --out /data/templeRing.zarr --overwrite --iterations 5
        --scheduler tcp://scheduler:8786 &&
        depfusion export /data/templeRing.zarr --format ply -o /data/templeRing.ply

volumes:
  stores: {}
