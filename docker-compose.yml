# PrivLLMSwarm on one Docker host: the three MPC parties, the simulator and four UAV nodes (urban-4), every
# command generated under MPC.  Needs the compose v2 CLI (`docker compose`, not Debian 12's docker-compose 1.29,
# which refuses the top-level `name`).  `docker compose up --build` builds the images (Dockerfile) and starts:
#
#   setup                one-shot, the only holder of the CA key: `privswarm deploy init` makes the deployment
#                        (CA, a key and certificate per party and UAV with the role = the service name in its
#                        SubjectAltName, MAVLink keys, the swarm beacons' key, the shipped model's weight shares,
#                        the UAVs' tokenizer-only model) in its own `setup-state` volume, then writes each
#                        role's own files, and no other's, into that role's `secrets-<role>` volume, owned by the
#                        role's uid (parties/role_files.py says who gets what).  It runs on every `up` and keeps
#                        what exists.  The setup image alone holds the model's plaintext weights.
#   operator-station-0/1 MPC parties 0 and 1 (`operator-station run --index 0|1`), Zenoh peer on 7447/tcp (TLS)
#   compute-server       MPC party 2 (`compute-server run`), Zenoh peer on 7447/tcp (TLS)
#   swarm-sim            the MuJoCo world (`swarm-sim run --idle`), MAVLink 2 (signed) for UAV i on 14580+i/udp
#   uav-0 .. uav-3       `uav-node run --uav-id i`: caption, share at the source, reconstruct, guard, MAVLink;
#                        swarm beacons (signed, encrypted with the swarm key) on 15580/udp
#
# Least privilege: every service but setup mounts only its own secrets volume, read-only, at /secrets, and
# (the simulator and the nodes) its own data volume at /data (the trace; the node's records, which hold its
# captions and commands); each role runs as its own uid (parties/role_files.py: parties 10010-10012, the
# simulator 10020, UAV i 10030+i), with every capability dropped, no new privileges and a read-only root
# filesystem (a tmpfs /tmp).  tests/system/test_compose_privilege.py checks all of this from this file.
# Configuration: deploy/compose/party.json (all three parties; the index comes from the command line) and
# deploy/compose/node.json (all four nodes), public, bind-mounted read-only.  No port is published to the host.
# Logs: every process logs to stdout/stderr (`docker compose logs`): the parties each batch, the nodes each
# decision cycle (kind, latency, guard decision; never a caption or a command, which stay in /data).
# `docker compose down` stops everything cleanly (SIGTERM: a party aborts its batch and tells its peers and
# clients; a node lands its UAV, node.json's on_shutdown; the simulator writes its report); all exit 0.
name: privswarm

x-build: &build
  context: .
  args:
    BASE_IMAGE: ${PRIVSWARM_BASE_IMAGE:-debian:bookworm-slim}
    PIP_OFFLINE: ${PRIVSWARM_PIP_OFFLINE:-0}

x-hardening: &hardening
  init: true
  read_only: true
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  tmpfs: ["/tmp:size=64m,mode=1777"]
  stop_grace_period: 20s

x-image: &image
  <<: *hardening
  build:
    <<: *build
    target: runtime
  image: privswarm:latest

x-party-health: &party-health
  healthcheck:
    test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
    interval: 5s
    timeout: 3s
    retries: 24

x-after-setup: &after-setup
  setup:
    condition: service_completed_successfully

services:
  setup:
    <<: *hardening
    build:
      <<: *build
      target: setup
    image: privswarm-setup:latest
    user: "0:0"
    cap_add: [CHOWN]  # to give each role's files to its uid; no other capability (not even DAC_OVERRIDE)
    command: ["privswarm", "deploy", "init", "/setup", "--uavs", "4", "--model", "/opt/privswarm/model",
              "--split-to", "/roles", "--owners"]
    volumes:
      - setup-state:/setup
      - secrets-operator-station-0:/roles/operator-station-0
      - secrets-operator-station-1:/roles/operator-station-1
      - secrets-compute-server:/roles/compute-server
      - secrets-swarm-sim:/roles/swarm-sim
      - secrets-uav-0:/roles/uav-0
      - secrets-uav-1:/roles/uav-1
      - secrets-uav-2:/roles/uav-2
      - secrets-uav-3:/roles/uav-3

  operator-station-0:
    <<: [*image, *party-health]
    user: "10010:10010"
    command: ["operator-station", "run", "--index", "0", "--config", "/etc/privswarm/party.json"]
    expose: ["7447"]
    volumes: ["secrets-operator-station-0:/secrets:ro", "./deploy/compose:/etc/privswarm:ro"]
    depends_on: *after-setup

  operator-station-1:
    <<: [*image, *party-health]
    user: "10011:10011"
    command: ["operator-station", "run", "--index", "1", "--config", "/etc/privswarm/party.json"]
    expose: ["7447"]
    volumes: ["secrets-operator-station-1:/secrets:ro", "./deploy/compose:/etc/privswarm:ro"]
    depends_on: *after-setup

  compute-server:
    <<: [*image, *party-health]
    user: "10012:10012"
    command: ["compute-server", "run", "--config", "/etc/privswarm/party.json"]
    expose: ["7447"]
    volumes: ["secrets-compute-server:/secrets:ro", "./deploy/compose:/etc/privswarm:ro"]
    depends_on: *after-setup

  swarm-sim:
    <<: *image
    user: "10020:10020"
    command: ["swarm-sim", "run", "--scenario", "urban-4", "--idle", "--bind", "0.0.0.0", "--keys-dir",
              "/secrets/keys", "--duration", "3600", "--trace", "/data/trace.jsonl", "--status-every", "30"]
    expose: ["14580-14583/udp"]
    volumes: ["secrets-swarm-sim:/secrets:ro", "data-swarm-sim:/data"]
    depends_on: *after-setup

  uav-0: &uav
    <<: *image
    user: "10030:10030"
    command: ["uav-node", "run", "--uav-id", "0", "--config", "/etc/privswarm/node.json"]
    expose: ["15580/udp"]
    volumes: ["secrets-uav-0:/secrets:ro", "data-uav-0:/data", "./deploy/compose:/etc/privswarm:ro"]
    depends_on:
      operator-station-0: {condition: service_healthy}
      operator-station-1: {condition: service_healthy}
      compute-server: {condition: service_healthy}
      swarm-sim: {condition: service_started}

  uav-1:
    <<: *uav
    user: "10031:10031"
    command: ["uav-node", "run", "--uav-id", "1", "--config", "/etc/privswarm/node.json"]
    volumes: ["secrets-uav-1:/secrets:ro", "data-uav-1:/data", "./deploy/compose:/etc/privswarm:ro"]

  uav-2:
    <<: *uav
    user: "10032:10032"
    command: ["uav-node", "run", "--uav-id", "2", "--config", "/etc/privswarm/node.json"]
    volumes: ["secrets-uav-2:/secrets:ro", "data-uav-2:/data", "./deploy/compose:/etc/privswarm:ro"]

  uav-3:
    <<: *uav
    user: "10033:10033"
    command: ["uav-node", "run", "--uav-id", "3", "--config", "/etc/privswarm/node.json"]
    volumes: ["secrets-uav-3:/secrets:ro", "data-uav-3:/data", "./deploy/compose:/etc/privswarm:ro"]

# The data volumes start as the image's /data (mode 1777), so each role's uid can write its own.
volumes:
  setup-state:
  secrets-operator-station-0:
  secrets-operator-station-1:
  secrets-compute-server:
  secrets-swarm-sim:
  secrets-uav-0:
  secrets-uav-1:
  secrets-uav-2:
  secrets-uav-3:
  data-swarm-sim:
  data-uav-0:
  data-uav-1:
  data-uav-2:
  data-uav-3:
