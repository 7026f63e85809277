# der as containers: `docker compose up` trains point-insertion with the four roles, and ends by itself.
#
#   docker compose up --build                       build the image (python:3.11-slim, torch's CPU wheels), train
#   docker compose up --scale actor=3               three actor containers, each its own actor id (its hostname)
#   docker compose up --exit-code-from learner      the command's exit code is the learner's
#   docker compose down -v                          remove the containers and the volumes: the next up starts over
#
# Settings, from the environment (or a .env file beside this one):
#   DER_CONFIG   run config, a path inside the container; ./configs is mounted there read-only, so edit
#                or add a file in ./configs and name it here        (default configs/point-insertion.yaml)
#   DER_RUN_ID   the run's id                                        (default compose)
#   DER_WORKERS  env worker processes per actor container            (default 2)
#   DER_ARGS     more flags for every service, e.g. "--set stop.success_rate=0.5 --set seed=3"
#   DER_IMAGE    the image every service runs                        (default der:latest)
#
# Every container is its own host on the compose network. The pool listens on the well-known Zenoh
# endpoint pool:7447; every other service connects to it and, through Zenoh gossip, to each other (a peer
# mesh: docs/architecture.md). Security is on: the one-shot `certs` step makes a CA and one certificate per
# role (once: it keeps what its volume holds) and copies each role's certificate and key into that role's
# own volume. A service container mounts only its role's volume, read-only: no container but `certs` ever
# sees the CA's key, and none sees another role's key. Every service shows its role's certificate over
# mutual TLS, with access-control rules per role (docs/security.md).
#
# The end: the learner stops at its stop rule (stop.* in the config) and announces it; every other service
# runs with --until-done and exits 0 when it hears that, the certs step when the learner's summary is
# written, so `docker compose up` returns. A container that
# fails is restarted (restart: on-failure) and picks up its state from the `runs` volume: shards and pool
# with --restore, the learner with --resume --fresh (from its newest checkpoint; afresh on its first
# start or when none loads, which its log says); a restarted actor keeps its hostname, so its id and seeds.
# Results: `docker compose cp learner:/app/runs/${DER_RUN_ID} ./runs` (progress.csv, summary.json, the
# checkpoints). Healthchecks (`docker compose ps`) ask the bus whether the service's liveliness token is
# live, with the service's own certificate.
x-service: &service
  image: ${DER_IMAGE:-der:latest}
  build: .
  restart: on-failure
  stop_grace_period: 20s

# A check is one short `der status` process: about 1.3 CPU-seconds here, so once a minute.
x-health: &health
  interval: 60s
  timeout: 15s
  retries: 3
  start_period: 60s

services:
  # The CA: makes the certificates (once: it keeps what its volume holds), copies each role's into that
  # role's volume, turns healthy, then waits, with no network at all, until the learner has written its
  # summary (the run is over) or compose stops it; either way it exits 0. It stays up rather than exiting
  # at once because compose (v1, and v2 without --abort-on-container-failure) ends a whole
  # `up --exit-code-from learner` as soon as any container exits.
  certs:
    <<: *service
    network_mode: none
    entrypoint: ["sh", "-c"]
    command:
      - >-
        trap 'echo "certs step stopped"; exit 0' TERM INT;
        der certs init /certs/ca --if-missing && der certs bundle /certs/ca /certs actor replay pool learner
        || exit 1; touch /tmp/ready;
        while [ ! runs/${DER_RUN_ID:-compose}/summary.json -nt /tmp/ready ]; do sleep 2 & wait $$!; done;
        echo "the learner has finished the run: certs step exits"
    volumes:
      - runs:/app/runs:ro
      - ca:/certs/ca
      - actor-cert:/certs/actor
      - replay-cert:/certs/replay
      - pool-cert:/certs/pool
      - learner-cert:/certs/learner
    healthcheck:
      test: ["CMD", "test", "-f", "/tmp/ready"]
      interval: 2s
      timeout: 2s
      retries: 60

  pool:
    <<: *service
    command: >-
      der-pool ${DER_CONFIG:-configs/point-insertion.yaml} --run-id ${DER_RUN_ID:-compose} --set bus.hub=null
      --restore --until-done --certs certs --listen tls/0.0.0.0:7447 ${DER_ARGS:-}
    volumes: [runs:/app/runs, pool-cert:/app/certs:ro, ./configs:/app/configs:ro]
    depends_on:
      certs: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "der", "status", "--run-id", "${DER_RUN_ID:-compose}", "--hub", "tls/127.0.0.1:7447",
             "--certs", "certs", "--as", "pool", "--expect", "pool"]

  replay-0:
    <<: *service
    command: >-
      der-replay ${DER_CONFIG:-configs/point-insertion.yaml} --run-id ${DER_RUN_ID:-compose} --shard-id 0
      --set bus.hub=null --restore --until-done --certs certs --listen tls/0.0.0.0:0 --connect tls/pool:7447
      ${DER_ARGS:-}
    volumes: [runs:/app/runs, replay-cert:/app/certs:ro, ./configs:/app/configs:ro]
    depends_on: [pool]
    healthcheck:
      <<: *health
      test: ["CMD", "der", "status", "--run-id", "${DER_RUN_ID:-compose}", "--hub", "tls/pool:7447",
             "--certs", "certs", "--as", "replay", "--expect", "replay/0"]

  replay-1:
    <<: *service
    command: >-
      der-replay ${DER_CONFIG:-configs/point-insertion.yaml} --run-id ${DER_RUN_ID:-compose} --shard-id 1
      --set bus.hub=null --restore --until-done --certs certs --listen tls/0.0.0.0:0 --connect tls/pool:7447
      ${DER_ARGS:-}
    volumes: [runs:/app/runs, replay-cert:/app/certs:ro, ./configs:/app/configs:ro]
    depends_on: [pool]
    healthcheck:
      <<: *health
      test: ["CMD", "der", "status", "--run-id", "${DER_RUN_ID:-compose}", "--hub", "tls/pool:7447",
             "--certs", "certs", "--as", "replay", "--expect", "replay/1"]

  learner:
    <<: *service
    command: >-
      der-learner ${DER_CONFIG:-configs/point-insertion.yaml} --run-id ${DER_RUN_ID:-compose} --set bus.hub=null
      --resume --fresh --certs certs --listen tls/0.0.0.0:0 --connect tls/pool:7447 ${DER_ARGS:-}
    volumes: [runs:/app/runs, learner-cert:/app/certs:ro, ./configs:/app/configs:ro]
    depends_on: [pool]
    healthcheck:
      <<: *health
      test: ["CMD", "der", "status", "--run-id", "${DER_RUN_ID:-compose}", "--hub", "tls/pool:7447",
             "--certs", "certs", "--as", "learner", "--expect", "learner"]

  actor:
    <<: *service
    command: >-
      der-actor ${DER_CONFIG:-configs/point-insertion.yaml} --run-id ${DER_RUN_ID:-compose} --actor-id auto
      --workers ${DER_WORKERS:-2} --set bus.hub=null --until-done --certs certs --listen tls/0.0.0.0:0
      --connect tls/pool:7447 ${DER_ARGS:-}
    volumes: [runs:/app/runs, actor-cert:/app/certs:ro, ./configs:/app/configs:ro]
    depends_on: [pool, replay-0, replay-1, learner]
    healthcheck:
      <<: *health
      test: ["CMD-SHELL", "der status --run-id ${DER_RUN_ID:-compose} --hub tls/pool:7447 --certs certs
             --as actor --expect actor/$$(hostname)"]

volumes:
  runs:
  ca:
  actor-cert:
  replay-cert:
  pool-cert:
  learner-cert:
