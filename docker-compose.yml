# docker compose up --build                 API on http://localhost:8000
# docker compose up --scale worker=3        three workers on one queue, one bucket
#
# Nothing is shared on disk: the API and the workers keep every job's files in the bucket
# of the SeaweedFS service (S3), each worker designs in its own scratch folder. Workers on
# other machines need only REDIS_URL, EDIBLE_CAUSTICS_STORAGE_URL and the AWS_* lines below,
# pointed at addresses they can reach (README, "Scaling out").
x-s3: &s3
  EDIBLE_CAUSTICS_STORAGE_URL: s3://edible-caustics/jobs
  AWS_ENDPOINT_URL: http://seaweedfs:8333
  AWS_ACCESS_KEY_ID: edible-caustics
  AWS_SECRET_ACCESS_KEY: change-me-edible-caustics-secret
  AWS_DEFAULT_REGION: us-east-1
  # presigned download links are signed for the address browsers use
  EDIBLE_CAUSTICS_S3_PUBLIC_URL: http://localhost:8333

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

  seaweedfs:
    build:
      context: .
      target: seaweedfs
    image: edible-caustics-seaweedfs:latest
    # One process: master, volume, filer and the S3 gateway; the identity below is the one
    # the AWS_* variables use. Inside the compose network only (no ports published but the
    # S3 port, on the host's loopback, for presigned downloads).
    entrypoint: ["/bin/sh", "-c"]
    command:
      - |
        printf '%s' '{"identities":[{"name":"caustics","credentials":[{"accessKey":"edible-caustics","secretKey":"change-me-edible-caustics-secret"}],"actions":["Admin","Read","Write","List","Tagging"]}]}' > /data/s3.json
        exec weed server -dir=/data -ip=seaweedfs -ip.bind=0.0.0.0 -filer -s3 \
          -s3.port=8333 -s3.config=/data/s3.json -s3.port.iceberg=0 -s3.port.lance=0 \
          -master.volumeSizeLimitMB=1024
    ports:
      - "127.0.0.1:8333:8333"
    volumes:
      - s3-data:/data
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 8333), 3)"]
      interval: 5s
      timeout: 5s
      retries: 24
    restart: unless-stopped

  # The operator's step, once: the bucket exists before the API and the workers start.
  bucket:
    image: edible-caustics:latest
    command: ["python", "-m", "app.core.storage", "--create-bucket"]
    environment:
      <<: *s3
    depends_on:
      seaweedfs:
        condition: service_healthy
    restart: on-failure

  api:
    build:
      context: .
      target: app
    image: edible-caustics:latest
    command: ["uvicorn", "app.main:app", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
    environment:
      <<: *s3
      REDIS_URL: redis://redis:6379/0
    ports:
      - "8000:8000"
    volumes:
      - api-data:/data    # the API keys (keys.json); job files are in the bucket
    depends_on:
      redis:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    image: edible-caustics:latest
    # Each replica forks a work horse per job; the horse imports Mitsuba itself. Its scratch
    # folder is its own (the container's), nothing is shared with the API.
    command: ["python", "-m", "worker.service", "worker"]
    environment:
      <<: *s3
      REDIS_URL: redis://redis:6379/0
    depends_on:
      redis:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
    # The compiled Dr.Jit kernels (~/.drjit) and the engine's geometric tables
    # (~/.cache/edible-caustics, engine/cache.py) outlive the container: a worker's first
    # design otherwise builds them again (a few seconds: 31.3 s against 28.1 s warm).
    volumes:
      - worker-drjit:/home/caustics/.drjit
      - worker-cache:/home/caustics/.cache
    # A warm shutdown waits for the running design; give it time before SIGKILL (the job
    # is then re-queued and resumes, on any worker, from its checkpoint in the bucket).
    stop_grace_period: 2m
    restart: unless-stopped

volumes:
  redis-data:
  s3-data:
  api-data:
  worker-drjit:
  worker-cache:
