# docker compose up --build                 API on http://localhost:8000
# docker compose up --scale worker=3        three workers on one queue
services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: edible-caustics:latest
    command: ["uvicorn", "app.main:app", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
    environment:
      REDIS_URL: redis://redis:6379/0
      EDIBLE_CAUSTICS_STORAGE_DIR: /data/storage
    ports:
      - "8000:8000"
    volumes:
      - storage:/data/storage
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    image: edible-caustics:latest
    build: .
    # Each replica forks a work horse per job; the horse imports Mitsuba itself.
    command: ["python", "-m", "worker.service", "worker"]
    environment:
      REDIS_URL: redis://redis:6379/0
      EDIBLE_CAUSTICS_STORAGE_DIR: /data/storage
    volumes:
      - storage:/data/storage
    depends_on:
      redis:
        condition: service_healthy
    # A warm shutdown waits for the running design; give it time before SIGKILL (the job
    # is then re-queued and resumes from its checkpoint).
    stop_grace_period: 2m
    restart: unless-stopped

volumes:
  redis-data:
  storage:
