# pushgen on one Docker host or as the template of a cluster: PostgreSQL (jobs), an S3 store
# (MinIO here; any S3 works), the coordinator, N workers, one trainer, Prometheus and Grafana
# with the pushgen dashboard. Every service has its own address on the private network
# `pushgen`; gRPC between them is TLS with the certificates of deploy/gen-secrets.sh.
#
#   deploy/gen-secrets.sh                       # token, CA, coordinator certificate, DB password
#   deploy/build-images.sh                      # pushgen:dev and pushgen-trainer:dev
#   docker compose -f deploy/compose.yaml up -d --scale worker=4
#   docker compose -f deploy/compose.yaml run --rm -T cli pushgen submit --preset quick
#   docker compose -f deploy/compose.yaml run --rm -T cli pushgen watch ID
#   docker compose -f deploy/compose.yaml run --rm -T cli pushgen report ID
#
# Published ports (PUSHGEN_*_PUBLISH: [ADDRESS:]PORT, "127.0.0.1:" for a free loopback port):
# Grafana: http://localhost:3000 (admin / $PUSHGEN_GRAFANA_PASSWORD, default admin), dashboard
# "pushgen". Prometheus: http://localhost:9090. Coordinator metrics: http://localhost:7071/metrics.
# Not root? Run the services as yourself so they can read the secrets gen-secrets.sh made:
# `export PUSHGEN_UID=$(id -u) PUSHGEN_GID=$(id -g)`. GPU trainer: add -f deploy/compose.gpu.yaml.
# Works with Compose v2 (`docker compose`) and docker-compose 1.29.

x-s3-client: &s3-client
  # The artifact store as the workers and trainer reach it (object_store reads AWS_*).
  AWS_ENDPOINT_URL: ${PUSHGEN_S3_ENDPOINT:-http://s3:9000}
  AWS_ACCESS_KEY_ID: ${PUSHGEN_S3_ACCESS_KEY:-pushgen}
  AWS_SECRET_ACCESS_KEY: ${PUSHGEN_S3_SECRET_KEY:-pushgen-secret}
  AWS_REGION: ${PUSHGEN_S3_REGION:-us-east-1}
  AWS_ALLOW_HTTP: "true"

x-agent: &agent
  # What a worker and a trainer share: where the coordinator is, its CA, the token file.
  PUSHGEN_ENDPOINT: https://coordinator:7070
  PUSHGEN_TLS_CA: /run/secrets/ca.pem
  PUSHGEN_TOKEN_FILE: /run/secrets/token
  RUST_LOG: ${PUSHGEN_LOG:-info}

services:
  postgres:
    image: ${PUSHGEN_POSTGRES_IMAGE:-postgres:15}
    environment:
      POSTGRES_USER: pushgen
      POSTGRES_DB: pushgen
      POSTGRES_PASSWORD_FILE: /run/secrets/pg-password
    secrets: [pg-password]
    volumes: [postgres:/var/lib/postgresql/data]
    # Healthy once the server listens on TCP (during its first initialisation it listens on
    # its socket only), so the coordinator does not start against a database being made.
    healthcheck:
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-U", "pushgen", "-d", "pushgen"]
      interval: 2s
      timeout: 3s
      retries: 60
    networks: [pushgen]
    restart: unless-stopped

  s3:
    image: ${PUSHGEN_MINIO_IMAGE:-minio/minio:latest}
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${PUSHGEN_S3_ACCESS_KEY:-pushgen}
      MINIO_ROOT_PASSWORD: ${PUSHGEN_S3_SECRET_KEY:-pushgen-secret}
    volumes: [s3:/data]
    networks: [pushgen]
    restart: unless-stopped

  # Makes the bucket once (pushgen writes objects, it does not create buckets).
  s3-init:
    image: ${PUSHGEN_MINIO_CLIENT_IMAGE:-minio/mc:latest}
    entrypoint: ["sh", "-c"]
    command:
      - >-
        until mc alias set s3 http://s3:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD"; do sleep 1; done
        && mc mb --ignore-existing s3/${PUSHGEN_BUCKET:-pushgen}
    environment:
      MINIO_ROOT_USER: ${PUSHGEN_S3_ACCESS_KEY:-pushgen}
      MINIO_ROOT_PASSWORD: ${PUSHGEN_S3_SECRET_KEY:-pushgen-secret}
    depends_on: [s3]
    networks: [pushgen]
    restart: "no"

  coordinator:
    image: pushgen:${PUSHGEN_TAG:-dev}
    user: "${PUSHGEN_UID:-10001}:${PUSHGEN_GID:-10001}"
    init: true
    command: ["pushgen-coordinator", "serve"]
    environment:
      # The password is not in the URL (the coordinator logs its store URL): sqlx reads it
      # from the libpq password file.
      PUSHGEN_DB: postgres://pushgen@postgres:5432/pushgen
      PGPASSFILE: /run/secrets/pgpass
      PUSHGEN_ARTIFACTS: s3://${PUSHGEN_BUCKET:-pushgen}/${PUSHGEN_PREFIX:-pushgen}
      PUSHGEN_LISTEN: 0.0.0.0:7070
      PUSHGEN_METRICS_LISTEN: 0.0.0.0:7071
      PUSHGEN_TOKEN_FILE: /run/secrets/token
      PUSHGEN_TLS_CERT: /run/secrets/tls.crt
      PUSHGEN_TLS_KEY: /run/secrets/tls.key
      PUSHGEN_LEASE_TTL_S: ${PUSHGEN_LEASE_TTL_S:-30}
      PUSHGEN_HEARTBEAT_S: ${PUSHGEN_HEARTBEAT_S:-5}
      RUST_LOG: ${PUSHGEN_LOG:-info}
    secrets: [token, tls.crt, tls.key, pgpass]
    ports:
      - "${PUSHGEN_GRPC_PUBLISH:-7070}:7070"
      - "${PUSHGEN_METRICS_PUBLISH:-7071}:7071"
    healthcheck:
      # The metrics port answers once the store is open and both listeners are bound (the
      # image has no curl; bash's /dev/tcp is enough for one GET).
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/7071 && printf 'GET /metrics HTTP/1.0\\r\\n\\r\\n' >&3 && head -n1 <&3 | grep -q ' 200 '"]
      interval: 5s
      timeout: 3s
      retries: 12
    depends_on:
      postgres:
        condition: service_healthy
    networks: [pushgen]
    restart: unless-stopped

  worker:
    image: pushgen:${PUSHGEN_TAG:-dev}
    user: "${PUSHGEN_UID:-10001}:${PUSHGEN_GID:-10001}"
    init: true
    # A name per replica (HOSTNAME is the container's id); threads: PUSHGEN_THREADS, all
    # cores by default.
    command: ["bash", "-c", "exec pushgen-worker --name \"worker-$$HOSTNAME\""]
    environment:
      <<: [*s3-client, *agent]
      PUSHGEN_DRAIN_TIMEOUT_S: 30
    secrets: [token, ca.pem]
    # SIGTERM: the worker stops leasing, finishes its job for up to 30 s, then releases it
    # (ReleaseJob); the grace period leaves it that time.
    stop_grace_period: 40s
    depends_on: [coordinator]
    networks: [pushgen]
    restart: unless-stopped

  trainer:
    image: pushgen-trainer:${PUSHGEN_TAG:-dev}
    user: "${PUSHGEN_UID:-10001}:${PUSHGEN_GID:-10001}"
    init: true
    command: ["bash", "-c", "exec pushgen-trainer serve --name \"trainer-$$HOSTNAME\""]
    environment:
      <<: [*s3-client, *agent]
      PUSHGEN_DRAIN_TIMEOUT_S: 30
      PUSHGEN_DEVICE: ${PUSHGEN_TRAINER_DEVICE:-auto}
    secrets: [token, ca.pem]
    stop_grace_period: 40s
    depends_on: [coordinator]
    networks: [pushgen]
    restart: unless-stopped

  # The CLI on the network: `docker compose run --rm -T cli pushgen status`.
  cli:
    image: pushgen:${PUSHGEN_TAG:-dev}
    user: "${PUSHGEN_UID:-10001}:${PUSHGEN_GID:-10001}"
    profiles: [cli]
    environment:
      PUSHGEN_ENDPOINT: https://coordinator:7070
      PUSHGEN_TLS_CA: /run/secrets/ca.pem
      # `pushgen` reads the token from DATA/token.
      PUSHGEN_DATA: /run/secrets
    secrets: [token, ca.pem]
    networks: [pushgen]

  prometheus:
    image: ${PUSHGEN_PROMETHEUS_IMAGE:-prom/prometheus:v2.53.0}
    command: ["--config.file=/etc/pushgen/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./prometheus/prometheus.yml:/etc/pushgen/prometheus.yml:ro
      - prometheus:/prometheus
    ports: ["${PUSHGEN_PROMETHEUS_PUBLISH:-9090}:9090"]
    networks: [pushgen]
    restart: unless-stopped

  grafana:
    image: ${PUSHGEN_GRAFANA_IMAGE:-grafana/grafana:11.1.0}
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${PUSHGEN_GRAFANA_PASSWORD:-admin}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/pushgen.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["${PUSHGEN_GRAFANA_PUBLISH:-3000}:3000"]
    depends_on: [prometheus]
    networks: [pushgen]
    restart: unless-stopped

networks:
  pushgen:
    driver: bridge

volumes:
  postgres:
  s3:
  prometheus:

secrets:
  token:
    file: ${PUSHGEN_SECRETS:-./secrets}/token
  ca.pem:
    file: ${PUSHGEN_SECRETS:-./secrets}/ca.pem
  tls.crt:
    file: ${PUSHGEN_SECRETS:-./secrets}/tls.crt
  tls.key:
    file: ${PUSHGEN_SECRETS:-./secrets}/tls.key
  pg-password:
    file: ${PUSHGEN_SECRETS:-./secrets}/pg-password
  pgpass:
    file: ${PUSHGEN_SECRETS:-./secrets}/pgpass
