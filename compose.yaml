# mapswarm past one machine: PostgreSQL, one API node that runs no jobs itself, and
# workers that claim missions and evaluation shards from the database. The API node and
# the workers are the same image (the Dockerfile's).
#   docker compose up --build                       # 2 workers
#   docker compose up --build --scale worker=6      # 6 workers
# More machines: run `mapswarm worker --database postgres://…` on each (README, "Scaling out").
name: mapswarm

x-database: &database
  MAPSWARM_DATABASE: postgres://mapswarm:${MAPSWARM_DB_PASSWORD:-mapswarm}@db:5432/mapswarm

services:
  db:
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: mapswarm
      POSTGRES_PASSWORD: ${MAPSWARM_DB_PASSWORD:-mapswarm}
      POSTGRES_DB: mapswarm
    volumes:
      - db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mapswarm -d mapswarm"]
      interval: 5s
      timeout: 3s
      retries: 30

  api:
    build: .
    image: mapswarm:latest
    command: ["mapswarm", "serve", "--bind", "0.0.0.0:8080", "--data", "/data", "--workers", "0"]
    environment:
      <<: *database
      MAPSWARM_ALLOWED_HOSTS: ${MAPSWARM_ALLOWED_HOSTS:-localhost}
    ports:
      - "8080:8080"
    volumes:
      - api-data:/data
    depends_on:
      db:
        condition: service_healthy
    restart: unless-stopped
    stop_grace_period: 20s

  worker:
    image: mapswarm:latest
    command: ["mapswarm", "worker", "--threads", "1", "--data", "/home/mapswarm/scratch"]
    environment:
      <<: *database
    deploy:
      replicas: 2
    # The image's health check asks the API port, which a worker does not open.
    healthcheck:
      disable: true
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_started
    restart: unless-stopped
    # SIGTERM: a worker gives its running work back to the queue, then exits.
    stop_grace_period: 20s

volumes:
  db:
  api-data:
