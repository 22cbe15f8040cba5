# The hetdat image: one image for the router, every agent and the recorder
# (see docker-compose.yml). Build: docker build -t hetdat .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# Sources, pyproject.toml, README.md and the example scenarios (see .dockerignore).
COPY . .
RUN pip install . \
 && useradd --create-home --uid 1000 hetdat \
 && mkdir -p /out /secrets \
 && chown hetdat /out /secrets \
 && chmod 700 /secrets

USER hetdat
# Scenario paths such as examples/paper-filter.toml are relative to /app; outputs go to /out.
# /secrets: what `hetdat secrets` writes for a run (docker-compose.yml); owned by hetdat, 0700, so a
# named volume mounted there starts with that owner and mode.
VOLUME ["/out", "/secrets"]
EXPOSE 7447
ENTRYPOINT ["hetdat"]
CMD ["--help"]
