# EFRS service image: `efrs serve` on port 8000, replaying the bundled recording by default.
#   docker run -p 8000:8000 efrs-service        (then http://localhost:8000/; -p 127.0.0.1:8000:8000 keeps it local)
# On hardware, mount a config with source.kind: live and pass it. One process owns the sensors:
# run a single container, never --privileged.
#   docker run -p 8000:8000 --group-add dialout --group-add plugdev \
#     --device /dev/serial/by-id/usb-Xsens_...-if00-port0 \
#     -v /dev/bus/usb:/dev/bus/usb --device-cgroup-rule 'c 189:* rmw' \
#     -v /opt/royale/python:/opt/royale:ro -e EFRS_ROYPY_DIR=/opt/royale \
#     -v "$PWD/live.yaml:/etc/efrs/config.yaml:ro" efrs-service \
#     efrs --config /etc/efrs/config.yaml serve --host 0.0.0.0 --port 8000
# roypy ships with pmd's Royale SDK and may not be redistributed: mount it, do not bake it in.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

RUN groupadd --system efrs && useradd --system --gid efrs --groups dialout,plugdev --home-dir /app efrs

WORKDIR /app
# setup.py is the build hook that bundles config.yaml, models/ and the recordings into the
# installed package: a regular install has no checkout beside it to read them from.
COPY pyproject.toml setup.py README.md config.yaml ./
COPY drivers ./drivers
COPY efrs_service ./efrs_service
COPY fakes ./fakes
COPY models ./models
# The change-point edge search is a C extension (setup.py): the slim image has no compiler, so one
# is installed for the build and removed with it, in one layer.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install --no-cache-dir . \
    && apt-get purge -y --auto-remove gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
# service.recordings_dir is relative to the working directory, which root owns.
RUN install -d -o efrs -g efrs /app/recordings

USER efrs
EXPOSE 8000
# The slim image has no curl; urlopen raises (exit 1) on a refused connection or an HTTP error.
HEALTHCHECK --interval=30s --timeout=5s --start-period=15s --retries=3 CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
# Published ports reach a container's external interface, not its loopback: bind all of them.
CMD ["efrs", "serve", "--host", "0.0.0.0", "--port", "8000"]
