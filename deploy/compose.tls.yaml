# TLS for deploy/compose.yaml: mutual TLS between scheduler, workers and the submit job.
#
#   deploy/tls/make-certs.sh deploy/tls/certs scheduler "DNS:scheduler,DNS:localhost,IP:127.0.0.1"
#   deploy/tls/make-certs.sh deploy/tls/certs worker
#   deploy/tls/make-certs.sh deploy/tls/certs client
#   chown -R 1000:1000 deploy/tls/certs   # the containers run as uid 1000
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml up -d --build
#   docker compose -f deploy/compose.yaml -f deploy/compose.tls.yaml run --rm submit
#
# ca-key.pem is not needed here; keep it elsewhere once the certificates are made.
services:
  scheduler:
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--protocol", "tls",
              "--dashboard-address", ":8787",
              "--tls-ca-file", "/certs/ca.pem",
              "--tls-cert", "/certs/scheduler-cert.pem", "--tls-key", "/certs/scheduler-key.pem"]
    volumes:
      - ./tls/certs:/certs:ro

  worker:
    command: ["dask", "worker", "tls://scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--memory-limit", "4GiB",
              "--tls-ca-file", "/certs/ca.pem",
              "--tls-cert", "/certs/worker-cert.pem", "--tls-key", "/certs/worker-key.pem"]
    volumes:
      - ./tls/certs:/certs:ro

  submit:
    volumes:
      - ./tls/certs:/certs:ro
    command:
      - sh
      - -c
      - >-
        depfusion import middlebury /scenes/templeRing/templeR_par.txt --images /scenes/templeRing
        --out /data/templeRing --overwrite &&
        depfusion match /data/templeRing &&
        depfusion run /data/templeRing --out /data/templeRing.zarr --overwrite --iterations 5
        --scheduler tls://scheduler:8786 --tls-config /certs/client-tls.json &&
        depfusion export /data/templeRing.zarr --format ply -o /data/templeRing.ply
