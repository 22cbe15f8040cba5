# The paper's example (examples/paper-filter.toml, Algorithm 2) as containers: one Zenoh router,
# one container per agent (ids 1..6, clients of the router, reached by its service name) and a
# recorder, all from the one image of the Dockerfile, sharing the volume "out" at /out.
#
#   docker compose up --build      # agents and recorder stop by themselves; then Ctrl-C
#   docker compose down            # add -v to delete the outputs too
#
# A lockstep run needs every agent: each waits (run.timeout_s) for its neighbours, so all six
# must start; they start once the router accepts connections (its healthcheck). The recorder
# writes /out/recording/recording.rrd and stops when all six agents report done or error; the
# agents write their own trajectory files to /out/agents.
services:
  router:
    build: .
    image: hetdat:latest
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    expose: ["7447"]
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
    command: ["agent", "examples/paper-filter.toml", "--id", "1", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
  agent-2:
    build: .
    image: hetdat:latest
    command: ["agent", "examples/paper-filter.toml", "--id", "2", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
  agent-3:
    build: .
    image: hetdat:latest
    command: ["agent", "examples/paper-filter.toml", "--id", "3", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
  agent-4:
    build: .
    image: hetdat:latest
    command: ["agent", "examples/paper-filter.toml", "--id", "4", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
  agent-5:
    build: .
    image: hetdat:latest
    command: ["agent", "examples/paper-filter.toml", "--id", "5", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
  agent-6:
    build: .
    image: hetdat:latest
    command: ["agent", "examples/paper-filter.toml", "--id", "6", "--connect", "tcp/router:7447", "--run", "compose", "--out", "/out/agents"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
  recorder:
    build: .
    image: hetdat:latest
    entrypoint: ["python", "-m", "sim.record"]
    command: ["live", "--run", "compose", "--connect", "tcp/router:7447", "--out", "/out/recording", "--agents", "6"]
    depends_on:
      router:
        condition: service_healthy
    volumes: ["out:/out"]
volumes:
  out:
