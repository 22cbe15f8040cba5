# paper-filter (paper-filter.toml), run 'compose': written by hetdat compose.
# One host: the router (its port published), 6 agents, the recorder, collect.
# The image: docker build -t hetdat:latest . in the hetdat repository (on every host, or push it).
# The scenario is mounted at /scenario (read-only), not built in: the image runs any team.
# The router's TCP port 7447 is published on this host (open it to agents from elsewhere).
# Start window: every agent must be up within run.timeout_s = 10 s of the first, and the recorder and
# collect with them (the agents wait for both); else the run stops naming who is missing.
# collect says when every agent has finished or been lost (docker compose logs -f collect), then
# writes the run's summary.json, trajectory.npz and figure into out/: no file is copied by hand.
#   docker compose up --build    # agents, recorder and collect stop by themselves; then Ctrl-C
#   docker compose cp collect:/out ./out   # the run's summary.json, trajectory.npz, figures
# The one-shot service 'secrets' writes fresh credentials (0600) into the volume 'secrets' at every
# up; the router admits only those users and its access control lets agent i publish only under
# hetdat/<run>/agent/<i>/** and its results key. Every container runs as the image's user (uid
# 10001), so on one host the modes do not keep one container from another's file: for
# several hosts, hetdat compose --hosts FILE gives each host only its own credentials.
services:
  secrets:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    command: ["secrets", "/scenario/paper-filter.toml", "--run", "compose", "--out", "/secrets"]
    volumes: ["./examples:/scenario:ro", "secrets:/secrets"]
  router:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--users", "/secrets/users", "--acl", "/secrets/acl.json5"]
    ports: ["7447:7447"]
    volumes: ["secrets:/secrets:ro"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      start_period: "20s"
      start_interval: "1s"
      interval: "30s"
      timeout: "2s"
      retries: 3
    depends_on:
      secrets:
        condition: "service_completed_successfully"
  agent-1:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "/scenario/paper-filter.toml", "--id", "1", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-1.cred", "--await-recorder", "--send-results"]
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
    depends_on:
      router:
        condition: "service_healthy"
  agent-2:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "/scenario/paper-filter.toml", "--id", "2", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-2.cred", "--await-recorder", "--send-results"]
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
    depends_on:
      router:
        condition: "service_healthy"
  agent-3:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "/scenario/paper-filter.toml", "--id", "3", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-3.cred", "--await-recorder", "--send-results"]
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
    depends_on:
      router:
        condition: "service_healthy"
  agent-4:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "/scenario/paper-filter.toml", "--id", "4", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-4.cred", "--await-recorder", "--send-results"]
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
    depends_on:
      router:
        condition: "service_healthy"
  agent-5:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "/scenario/paper-filter.toml", "--id", "5", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-5.cred", "--await-recorder", "--send-results"]
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
    depends_on:
      router:
        condition: "service_healthy"
  agent-6:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "/scenario/paper-filter.toml", "--id", "6", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-6.cred", "--await-recorder", "--send-results"]
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
    depends_on:
      router:
        condition: "service_healthy"
  recorder:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    entrypoint: ["python", "-m", "sim.record"]
    command: ["live", "--run", "compose", "--connect", "tcp/router:7447", "--out", "/out/recording", "--agents", "6", "--credentials", "/secrets/recorder.cred"]
    depends_on:
      router:
        condition: "service_healthy"
    volumes: ["out:/out", "secrets:/secrets:ro"]
  collect:
    build: "."
    image: "hetdat:latest"
    user: "10001:10001"
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["assemble", "/out", "--scenario", "/scenario/paper-filter.toml", "--run", "compose", "--connect", "tcp/router:7447", "--credentials", "/secrets/collector.cred"]
    depends_on:
      router:
        condition: "service_healthy"
    volumes: ["out:/out", "./examples:/scenario:ro", "secrets:/secrets:ro"]
volumes:
  out:
  secrets:
