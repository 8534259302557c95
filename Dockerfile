# Image of the job service (api, worker, robot_gateway, migrate): docker-compose.yml builds it.
# EXTRAS="[mock-controller]" adds the mocked controller's dependencies (the compose dev profile).
FROM python:3.11-slim
ARG EXTRAS=""
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml requirements.lock README.md alembic.ini ./
COPY aligner_engine aligner_engine
COPY aligner_cli aligner_cli
COPY services services
COPY mock_controller mock_controller
COPY migrations migrations
RUN pip install --no-cache-dir -c requirements.lock -e ".${EXTRAS}"
RUN useradd --create-home aligner && mkdir -p /data && chown aligner /data
USER aligner
ENV ALIGNER_DATA_DIR=/data
