# The paper's example (examples/paper-filter.toml, Algorithm 2) as containers: one Zenoh router,
# one container per agent (ids 1..6, clients of the router, reached by its service name) and a
# recorder, all from the one image of the Dockerfile, sharing the volume "out" at /out.
#
#   docker compose up --build      # agents and recorder stop by themselves; then Ctrl-C
#   docker compose down            # add -v to delete the outputs too
#
# Authenticated, least privilege: the one-shot service "secrets" (hetdat secrets) writes fresh
# credentials (one user:password file per agent and one for the recorder, mode 0600), the
# router's users file and its access control for the run "compose" into the volume "secrets";
# the router admits only those users and lets agent i publish only under
# hetdat/compose/agent/<i>/** and hear only its neighbours' data and the statuses; the recorder
# may only listen. Every service mounts the volume read-only and names its own file. All
# containers run as the same user, so the file modes do not keep one container from another's
# file: on several hosts, give each its own file instead (docker secrets, or a copy per host).
#
# Router, agents and recorder run zenoh on one worker thread each (ZENOH_RUNTIME, as `hetdat run`
# gives them: sim/net/processes.py ONE_WORKER_ZENOH_RUNTIME), which costs less CPU and misses fewer
# realtime deadlines on few cores than zenoh's pools of workers.
#
# A lockstep run needs every agent: each waits (run.timeout_s) for its neighbours, so all six
# must start; they start once the router accepts connections (its healthcheck). The recorder
# writes /out/recording/recording.rrd and stops when all six agents report done or error; the
# agents write their own trajectory files to /out/agents.
services:
  secrets:
    build: .
    image: hetdat:latest
    command: ["secrets", "examples/paper-filter.toml", "--run", "compose", "--out", "/secrets"]
    volumes: ["secrets:/secrets"]
  router:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--users", "/secrets/users", "--acl", "/secrets/acl.json5"]
    expose: ["7447"]
    depends_on:
      secrets:
        condition: service_completed_successfully
    volumes: ["secrets:/secrets:ro"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      start_period: 20s
      start_interval: 1s
      interval: 30s
      timeout: 2s
      retries: 3
  agent-1:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "examples/paper-filter.toml", "--id", "1", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-1.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
  agent-2:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "examples/paper-filter.toml", "--id", "2", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-2.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
  agent-3:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "examples/paper-filter.toml", "--id", "3", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-3.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
  agent-4:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "examples/paper-filter.toml", "--id", "4", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-4.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
  agent-5:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "examples/paper-filter.toml", "--id", "5", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-5.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
  agent-6:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    command: ["agent", "examples/paper-filter.toml", "--id", "6", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents", "--credentials", "/secrets/agent-6.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
  recorder:
    build: .
    image: hetdat:latest
    environment: {"ZENOH_RUNTIME": "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"}
    entrypoint: ["python", "-m", "sim.record"]
    command: ["live", "--run", "compose", "--connect", "tcp/router:7447", "--out", "/out/recording", "--agents", "6", "--credentials", "/secrets/recorder.cred"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out", "secrets:/secrets:ro"]
volumes:
  out:
  secrets:
