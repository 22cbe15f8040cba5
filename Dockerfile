# The hetdat image: one image for the router, every agent, the recorder and collect
# (see docker-compose.yml, and `hetdat compose` for your own scenario and hosts).
# Build: docker build -t hetdat .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# Sources, pyproject.toml, constraints.txt, README.md and the example scenarios (see .dockerignore).
COPY . .
# The tested versions (constraints.txt), so every host's image runs the same code.
# An unprivileged user of a fixed uid/gid 10001 (hetdat compose's SERVICE_UID: every service's `user:`),
# so the secrets and outputs a host's folder gives the containers can be chowned to it beforehand.
RUN pip install . -c constraints.txt \
 && groupadd --gid 10001 hetdat \
 && useradd --create-home --uid 10001 --gid 10001 hetdat \
 && mkdir -p /out /secrets \
 && chown hetdat:hetdat /out /secrets \
 && chmod 700 /secrets

USER 10001:10001
# Compose files mount the scenario at /scenario (read-only; the examples are also in /app/examples),
# the run's secrets at /secrets and the outputs at /out.
# /secrets: what `hetdat secrets` writes for a run (docker-compose.yml); owned by hetdat, 0700, so a
# named volume mounted there starts with that owner and mode.
VOLUME ["/out", "/secrets"]
EXPOSE 7447
ENTRYPOINT ["hetdat"]
CMD ["--help"]
