# pbrl on one Docker host: a coordinator, workers, and optionally PostgreSQL.
#
#   docker compose -f deploy/docker/compose.yaml up --build -d            # SQLite
#   docker compose -f deploy/docker/compose.yaml --env-file deploy/docker/postgres.env up --build -d
#   docker compose -f deploy/docker/compose.yaml up -d --scale worker=3
#   docker compose -f deploy/docker/compose.yaml run --rm keys pbrl jobs --host coordinator:5555 \
#       --server-key /etc/pbrl/keys/server.key --client-key /etc/pbrl/keys/clients/operator.key_secret
#
# The one-shot service `keys` makes the CURVE keys on first start, in the volume `keys` (the
# coordinator's), and copies what a worker needs, the coordinator's public key and the keypair of
# the client "worker" (role worker: it may only work, not submit or query), into `worker-keys`:
# the workers never see the server's secret. The client "operator" (role user) is for `pbrl`.
# The coordinator's port is published on the host, so that workers on other machines can join
# too, with their own keys (deploy/README.md).
name: pbrl

x-pbrl: &pbrl
  image: ${PBRL_IMAGE:-pbrl:latest}
  build:
    context: ../..
    dockerfile: deploy/docker/Dockerfile
  restart: unless-stopped

services:
  keys:
    <<: *pbrl
    restart: "no"
    command:
      - sh
      - -ec
      - |
        test -f /etc/pbrl/keys/server.key || coordinator keys init --dir /etc/pbrl/keys
        test -f /etc/pbrl/keys/clients/worker.key_secret || coordinator keys add-client worker --permission worker --dir /etc/pbrl/keys
        coordinator keys set-permission worker worker --dir /etc/pbrl/keys
        test -f /etc/pbrl/keys/clients/operator.key_secret || coordinator keys add-client operator --permission user --dir /etc/pbrl/keys
        cp /etc/pbrl/keys/server.key /etc/pbrl/keys/clients/worker.key_secret /etc/pbrl/worker-keys/
    volumes:
      - keys:/etc/pbrl/keys
      - worker-keys:/etc/pbrl/worker-keys

  coordinator:
    <<: *pbrl
    command:
      - coordinator
      - serve
      - --db
      - ${PBRL_DB:-sqlite:////var/lib/pbrl/pbrl.db}
      - --store
      - /var/lib/pbrl/store
      - --bind
      - tcp://0.0.0.0:5555
      - --keys
      - /etc/pbrl/keys
    ports:
      - "${PBRL_PORT:-5555}:5555"
    volumes:
      - state:/var/lib/pbrl
      - keys:/etc/pbrl/keys:ro
    depends_on:
      keys:
        condition: service_completed_successfully
      # Only with the profile postgres; without it the coordinator uses SQLite on `state`.
      postgres:
        condition: service_healthy
        required: false

  worker:
    <<: *pbrl
    command: [worker, join]
    # `worker join` reads its flags from these (a worker key may not run `pbrl` commands: see the top).
    environment:
      PBRL_HOST: coordinator:5555
      PBRL_SERVER_KEY: /etc/pbrl/worker-keys/server.key
      PBRL_CLIENT_KEY: /etc/pbrl/worker-keys/worker.key_secret
      # Taken from the shell that runs compose, if set there. Every worker container sees all of
      # the host's cores: with several on one host, share them out with PBRL_PROCS (task
      # processes per worker).
      PBRL_PROCS:
    volumes:
      - worker-keys:/etc/pbrl/worker-keys:ro
    # A warm stop finishes the running tasks; those still running after this are killed and
    # re-placed by the coordinator from their last checkpoint.
    stop_grace_period: 60s
    depends_on:
      keys:
        condition: service_completed_successfully

  postgres:
    image: postgres:16
    profiles: [postgres]
    restart: unless-stopped
    environment:
      POSTGRES_USER: pbrl
      POSTGRES_PASSWORD: ${PBRL_POSTGRES_PASSWORD:-pbrl}
      POSTGRES_DB: pbrl
    # Not published: only the coordinator, on the compose network, reaches it.
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: [CMD, pg_isready, --username=pbrl, --dbname=pbrl]
      interval: 2s
      timeout: 5s
      retries: 30

volumes:
  state:
  keys:
  worker-keys:
  postgres:
