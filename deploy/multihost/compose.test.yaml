# The multi-host test's override of deploy/compose.yaml (deploy/multihost/run.sh):
# - nothing is pulled: PostgreSQL, the S3 test server (moto) and Prometheus run from the
#   locally built pushgen-testinfra image; MinIO's bucket is made by s3-bucket.py; Grafana
#   (no Debian package, no registry) is left out through a profile that run.sh never enables;
# - the network is internal (no route out): containers reach each other by name, run.sh
#   reaches them with `docker exec`; run.sh publishes compose.yaml's ports on free loopback
#   ports only (PUSHGEN_*_PUBLISH=127.0.0.1:), so nothing on this host's ports is disturbed;
# - short leases (3 s, heartbeats every 0.5 s; PUSHGEN_TEST_LEASE_TTL_S, _HEARTBEAT_S) so the
#   faults take seconds, one thread per
#   worker and trainer so the bytes match the one-machine reference run exactly;
# - a `client` container, another host on the network, from which the CLI talks to the
#   coordinator over TLS.
services:
  postgres:
    image: pushgen-testinfra:${PUSHGEN_TAG:-dev}
    command: ["postgres-entrypoint.sh"]

  s3:
    image: pushgen-testinfra:${PUSHGEN_TAG:-dev}
    command: ["/opt/moto/bin/moto_server", "-H", "0.0.0.0", "-p", "9000"]
    environment:
      MOTO_ALLOW_NONEXISTENT_REGION: "true"

  s3-init:
    image: pushgen-testinfra:${PUSHGEN_TAG:-dev}
    entrypoint: []
    command: ["s3-bucket.py", "create", "http://s3:9000", "${PUSHGEN_BUCKET:-pushgen}"]

  coordinator:
    environment:
      PUSHGEN_LEASE_TTL_S: ${PUSHGEN_TEST_LEASE_TTL_S:-3}
      PUSHGEN_HEARTBEAT_S: ${PUSHGEN_TEST_HEARTBEAT_S:-0.5}
    # run.sh restarts it itself (the coordinator fault); Docker must not do it first.
    restart: "no"

  worker:
    environment:
      PUSHGEN_THREADS: 1
    restart: "no"

  trainer:
    environment:
      PUSHGEN_THREADS: 1
      PUSHGEN_DEVICE: cpu
    restart: "no"

  client:
    image: pushgen:${PUSHGEN_TAG:-dev}
    user: "${PUSHGEN_UID:-10001}:${PUSHGEN_GID:-10001}"
    init: true
    command: ["sleep", "infinity"]
    environment:
      PUSHGEN_ENDPOINT: https://coordinator:7070
      PUSHGEN_TLS_CA: /run/secrets/ca.pem
      PUSHGEN_DATA: /run/secrets
    secrets: [token, ca.pem]
    volumes: ["${PUSHGEN_TEST_SPEC_DIR:-./multihost}:/spec:ro"]
    networks: [pushgen]

  prometheus:
    image: pushgen-testinfra:${PUSHGEN_TAG:-dev}
    command: ["prometheus", "--config.file=/etc/pushgen/prometheus.yml", "--storage.tsdb.path=/prometheus"]

  grafana:
    profiles: [needs-a-registry]

networks:
  pushgen:
    internal: true
