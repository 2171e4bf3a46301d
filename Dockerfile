# EFRS service image. One process owns the sensors: run a single container, never --privileged.
#   docker run --group-add dialout --group-add plugdev \
#     --device /dev/serial/by-id/usb-Xsens_...-if00-port0 \
#     -v /dev/bus/usb:/dev/bus/usb --device-cgroup-rule 'c 189:* rmw' \
#     -v /opt/royale/python:/opt/royale:ro -e EFRS_ROYPY_DIR=/opt/royale efrs-service
# roypy ships with pmd's Royale SDK and may not be redistributed: mount it, do not bake it in.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

RUN groupadd --system efrs && useradd --system --gid efrs --groups dialout,plugdev --home-dir /app efrs

WORKDIR /app
COPY pyproject.toml README.md config.yaml ./
COPY drivers ./drivers
COPY efrs_service ./efrs_service
COPY fakes ./fakes
COPY models ./models
RUN pip install --no-cache-dir .

USER efrs
CMD ["efrs", "demo"]
