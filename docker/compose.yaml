# The service on several processes: API server, workers and PostgreSQL, one shared volume.
#
#   export ICGD_DB_PASSWORD=...                       # any secret of yours
#   docker compose -f docker/compose.yaml up -d db
#   docker compose -f docker/compose.yaml run --rm api icgd token create --user alice
#   docker compose -f docker/compose.yaml up -d
#
# The API listens on 0.0.0.0 inside its container, so it refuses to start without a token:
# create one first (printed once). Scale the workers with `--scale worker=N`.
name: icgd

x-icgd-env: &icgd-env
  ICGD_DATABASE_URL: postgresql://icgd:${ICGD_DB_PASSWORD:?set ICGD_DB_PASSWORD}@db:5432/icgd
  ICGD_STORAGE_DIR: /data

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: icgd
      POSTGRES_PASSWORD: ${ICGD_DB_PASSWORD:?set ICGD_DB_PASSWORD}
      POSTGRES_DB: icgd
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U icgd -d icgd"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: icgd:latest
    environment:
      <<: *icgd-env
      ICGD_HOST: 0.0.0.0
    command: ["uvicorn", "--factory", "service.app:create_app", "--host", "0.0.0.0",
              "--port", "8000", "--proxy-headers"]
    ports:
      - "8000:8000"
    volumes:
      - data:/data
    depends_on:
      db:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: icgd:latest
    environment:
      <<: *icgd-env
      ICGD_WORKER_SLOTS: "1"
    command: ["python", "-m", "worker"]
    volumes:
      - data:/data
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_started
    # SIGTERM makes the worker checkpoint its running jobs and put them back in the queue.
    stop_grace_period: 90s
    healthcheck:
      disable: true
    restart: unless-stopped

volumes:
  pgdata:
  data:
