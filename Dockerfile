# Image of the job service (api, worker, robot_gateway, migrate): docker-compose.yml builds it.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml requirements.lock README.md alembic.ini ./
COPY aligner_engine aligner_engine
COPY aligner_cli aligner_cli
COPY services services
COPY migrations migrations
RUN pip install --no-cache-dir -c requirements.lock -e .
RUN useradd --create-home aligner && mkdir -p /data && chown aligner /data
USER aligner
ENV ALIGNER_DATA_DIR=/data
