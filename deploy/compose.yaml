# The street scene (street-busy) as one container per device: a Zenoh router, the
# simulator (which also plays the two drones' autopilots, ArduPilot style, MAVLink over
# TCP 5760 and 5770), three camera agents, two drone agents and the evaluator, all from
# one image.
#
#   docker compose -f deploy/compose.yaml up --build
#
# Paths are relative to this file: the build context `..` is the repository root.
# The evaluator prints the metrics and writes /data/metrics.json (plus MOTChallenge
# boxes and ground-plane CSVs) into the `results` volume; cameras, sim and evaluator
# exit when the sequence ends, the router keeps running until `docker compose down`.
#
# The mesh runs over mutual TLS with access control: the one-shot `certs` service makes
# the site CA and a certificate per agent in the `certs` volume (the CA is kept across
# runs), the router takes only clients with one of them and lets each publish only on
# its own keys and hear only its possible neighbours.  On one host the agents share the
# volume; on real devices give each device ca.pem and its own <id>.pem / <id>.key only.

name: ommatidia

x-agent: &agent
  image: ommatidia:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      # e.g. TORCH_INDEX=https://download.pytorch.org/whl/cpu for a CPU-only image
      TORCH_INDEX: ${TORCH_INDEX:-}
  environment:
    OMMATIDIA_CONNECT: tls/router:7447
    OMMATIDIA_MODE: client
    OMMATIDIA_TLS: /certs
  volumes:
    - certs:/certs:ro
  depends_on:
    router:
      condition: service_healthy
  restart: "no"

services:
  certs:
    image: ommatidia:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        TORCH_INDEX: ${TORCH_INDEX:-}
    command: ["certs", "street-busy", "--out", "/certs"]
    volumes:
      - certs:/certs
    restart: "no"

  router:
    image: ommatidia:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        TORCH_INDEX: ${TORCH_INDEX:-}
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--config", "/etc/ommatidia/router.json",
              "--tls", "/certs", "--site", "street-busy"]
    volumes:
      - ./zenoh/router.json:/etc/ommatidia/router.json:ro
      - certs:/certs:ro
    depends_on:
      certs:
        condition: service_completed_successfully
    ports:
      # lets devices outside this host (e.g. systemd cameras) join; drop it to keep the
      # mesh inside the compose network
      - "7447:7447"
    healthcheck:
      # a client fails at once when no router answers: start the others only once it listens
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 2s
      timeout: 2s
      retries: 30
    restart: unless-stopped

  evaluator:
    <<: *agent
    command: ["evaluate", "street-busy", "--json", "/data/metrics.json", "--out", "/data"]
    volumes:
      - results:/data
      - certs:/certs:ro

  cam1:
    <<: *agent
    command: ["camera", "street-busy", "--id", "cam1", "--deadline-ms", "100"]

  cam2:
    <<: *agent
    command: ["camera", "street-busy", "--id", "cam2", "--deadline-ms", "100"]

  cam3:
    <<: *agent
    command: ["camera", "street-busy", "--id", "cam3", "--deadline-ms", "100"]

  # Each drone agent connects to its autopilot (here the simulator's; on a real drone,
  # e.g. --mavlink /dev/ttyAMA0,921600 to the flight controller), waits until it is
  # healthy, takes off, tracks and classifies on the mesh and flies where its viewpoint
  # policy sends it (--policy, default greedy; --policy hover for the centre-hover rule).
  drone1:
    <<: *agent
    command: ["drone", "street-busy", "--id", "drone1", "--mavlink", "tcp:sim:5760"]

  drone2:
    <<: *agent
    command: ["drone", "street-busy", "--id", "drone2", "--mavlink", "tcp:sim:5770"]

  sim:
    <<: *agent
    # waits (up to --wait-agents seconds) for the evaluator and every camera, then
    # steps frame by frame, at most at the frame rate while drones fly; serves the
    # autopilots on all interfaces so that the drone containers reach them
    command: ["sim", "street-busy", "--seed", "0", "--wait-agents", "120",
              "--mavlink-host", "0.0.0.0", "--mavlink-base-port", "5760"]

volumes:
  results:
  certs:
