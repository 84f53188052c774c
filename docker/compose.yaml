# Several stateless replicas behind nginx (docker/nginx.conf): any replica answers any plan,
# so replicas are added or removed freely (`docker compose up --scale flowmp=N`).
#   docker compose -f docker/compose.yaml up --build        -> http://127.0.0.1:8000
# tests/test_replicas.py runs the same nginx.conf in front of two local `flowmp serve`.
services:
  flowmp:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: flowmp:cpu
    deploy:
      replicas: 3
      resources:
        limits:
          cpus: "2"
          memory: 4g
    environment:
      FLOWMP_MAX_CONCURRENCY: "2"
      FLOWMP_MAX_BATCH: "1"          # micro-batching (1 = off); see README, "Scale-out"
      FLOWMP_BATCH_WAIT_MS: "2"
      FLOWMP_LOG_FORMAT: json
    expose:
      - "8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    restart: unless-stopped
    # SIGTERM drains in-flight plans for FLOWMP_SHUTDOWN_GRACE_S (20 s): Docker's default 10 s would kill them
    stop_grace_period: 25s

  nginx:
    image: nginx:1.27.3-alpine
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "127.0.0.1:8000:8080"
    depends_on:
      flowmp:
        condition: service_healthy
    restart: unless-stopped
