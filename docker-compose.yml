# PrivLLMSwarm on one Docker host: the three MPC parties, the simulator and four UAV nodes (urban-4),
# every command generated under MPC.  `docker compose up` builds the image (Dockerfile) and starts:
#
#   setup                one-shot: `privswarm deploy init /deploy --uavs 4`: the deployment CA, a key and
#                        certificate per party and UAV (CN = the role = the service name, which is in each
#                        certificate's SubjectAltName), the MAVLink signing keys and the UAVs' swarm beacon
#                        key (keys/swarm/swarm.key), the shipped model's weight
#                        shares, and the UAVs' tokenizer-only model directory, into the `deploy` volume
#   operator-station-0/1 MPC parties 0 and 1 (`operator-station run --index 0|1`), Zenoh peer on 7447/tcp (TLS)
#   compute-server       MPC party 2 (`compute-server run`), Zenoh peer on 7447/tcp (TLS)
#   swarm-sim            the MuJoCo world (`swarm-sim run --idle`), MAVLink 2 (signed) for UAV i on 14580+i/udp
#   uav-0 .. uav-3       `uav-node run --uav-id i`: caption, share at the source, reconstruct, guard, MAVLink;
#                        swarm beacons (signed, encrypted with keys/swarm/swarm.key) on 15580/udp
#
# Volumes: `deploy` (written once by setup, read-only for everyone else; on separate hosts give each node only
# its own role's files plus ca.pem, see docs/deployment.md) and `data` (the simulator's trace, the nodes' logs).
# Configuration: deploy/compose/party.json (all three parties; the index comes from the command line) and
# deploy/compose/node.json (all four nodes).  No port is published to the host: the services talk on the
# compose network only.
name: privswarm

x-image: &image
  build: .
  image: privswarm:latest
  init: true
  stop_grace_period: 20s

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
    <<: *image
    command: ["privswarm", "deploy", "init", "/deploy", "--uavs", "4"]
    volumes:
      - deploy:/deploy

  operator-station-0:
    <<: [*image, *party-health]
    command: ["operator-station", "run", "--index", "0", "--config", "/etc/privswarm/party.json"]
    expose: ["7447"]
    volumes: ["deploy:/deploy:ro", "./deploy/compose:/etc/privswarm:ro"]
    depends_on: *after-setup

  operator-station-1:
    <<: [*image, *party-health]
    command: ["operator-station", "run", "--index", "1", "--config", "/etc/privswarm/party.json"]
    expose: ["7447"]
    volumes: ["deploy:/deploy:ro", "./deploy/compose:/etc/privswarm:ro"]
    depends_on: *after-setup

  compute-server:
    <<: [*image, *party-health]
    command: ["compute-server", "run", "--config", "/etc/privswarm/party.json"]
    expose: ["7447"]
    volumes: ["deploy:/deploy:ro", "./deploy/compose:/etc/privswarm:ro"]
    depends_on: *after-setup

  swarm-sim:
    <<: *image
    command: ["swarm-sim", "run", "--scenario", "urban-4", "--idle", "--bind", "0.0.0.0", "--keys-dir",
              "/deploy/keys", "--duration", "3600", "--trace", "/data/trace.jsonl", "--quiet"]
    expose: ["14580-14583/udp"]
    volumes: ["deploy:/deploy:ro", "data:/data"]
    depends_on: *after-setup

  uav-0: &uav
    <<: *image
    command: ["uav-node", "run", "--uav-id", "0", "--config", "/etc/privswarm/node.json"]
    expose: ["15580/udp"]
    volumes: ["deploy:/deploy:ro", "data:/data", "./deploy/compose:/etc/privswarm:ro"]
    depends_on:
      operator-station-0: {condition: service_healthy}
      operator-station-1: {condition: service_healthy}
      compute-server: {condition: service_healthy}
      swarm-sim: {condition: service_started}

  uav-1:
    <<: *uav
    command: ["uav-node", "run", "--uav-id", "1", "--config", "/etc/privswarm/node.json"]

  uav-2:
    <<: *uav
    command: ["uav-node", "run", "--uav-id", "2", "--config", "/etc/privswarm/node.json"]

  uav-3:
    <<: *uav
    command: ["uav-node", "run", "--uav-id", "3", "--config", "/etc/privswarm/node.json"]

volumes:
  deploy:
  data:
