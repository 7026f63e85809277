# der as containers: `docker compose up` trains point-insertion with the four roles.
# Every container is its own host on the compose network. The pool listens on the well-known Zenoh
# endpoint pool:7447; every other service connects to it and, through Zenoh gossip, to each other.
# Security is on: the one-shot `certs` service makes a CA and one certificate per role in
# ./runs/certs (once; it keeps what is there), and every service shows its role's certificate over
# mutual TLS with access-control rules per role (docs/security.md). For several hosts, make the
# certificates once with `der certs init` and copy each host only the files its roles need.
# Multi-host operation (routers, several actor hosts) is completed in its own issue.
# A container that fails is restarted (restart: on-failure) and picks up its state from ./runs/compose:
# shards and pool with --restore, the learner with --resume. To start the run over, remove runs/compose.
x-service: &service
  image: der:latest
  build: .
  restart: on-failure
  stop_grace_period: 10s
  environment:
    DER_RUN_ID: compose
  volumes:
    - ./runs:/app/runs

services:
  certs:
    <<: *service
    restart: "no"
    command: der certs init runs/certs --if-missing

  pool:
    <<: *service
    command: >-
      der-pool configs/point-insertion.yaml --run-id compose --set bus.hub=null --restore
      --certs runs/certs --listen tls/0.0.0.0:7447
    depends_on:
      certs: {condition: service_completed_successfully}
    healthcheck:
      test: ["CMD", "der", "status", "--run-id", "compose", "--hub", "tls/127.0.0.1:7447", "--certs", "runs/certs"]
      interval: 10s
      timeout: 5s
      retries: 5

  replay-0:
    <<: *service
    command: >-
      der-replay configs/point-insertion.yaml --run-id compose --shard-id 0 --set bus.hub=null --restore
      --certs runs/certs --listen tls/0.0.0.0:0 --connect tls/pool:7447
    depends_on: [pool]

  replay-1:
    <<: *service
    command: >-
      der-replay configs/point-insertion.yaml --run-id compose --shard-id 1 --set bus.hub=null --restore
      --certs runs/certs --listen tls/0.0.0.0:0 --connect tls/pool:7447
    depends_on: [pool]

  learner:
    <<: *service
    command: >-
      der-learner configs/point-insertion.yaml --run-id compose --set bus.hub=null --resume
      --certs runs/certs --listen tls/0.0.0.0:0 --connect tls/pool:7447
    depends_on: [pool]

  actor:
    <<: *service
    command: >-
      der-actor configs/point-insertion.yaml --run-id compose --workers 2 --set bus.hub=null
      --certs runs/certs --listen tls/0.0.0.0:0 --connect tls/pool:7447
    depends_on: [pool, replay-0, replay-1, learner]
