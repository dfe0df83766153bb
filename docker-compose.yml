# docker compose up --build                 API on http://localhost:8000
# docker compose up --scale worker=3        three workers on one queue, one bucket
#
# Secrets: none are in this file. The `secrets` service writes random ones on first start
# into the `secrets` volume (a value set in .env, e.g. REDIS_PASSWORD=..., is taken instead);
# every service reads them from there. Redis needs its password (RQ unpickles job data, so
# whoever reaches Redis runs code on the workers); the API and the workers use an S3
# identity limited to the bucket, only the one-off `bucket` step the admin identity;
# /metrics needs EDIBLE_CAUSTICS_METRICS_KEY as a bearer (cat it from the volume).
# Behind a reverse proxy, set EDIBLE_CAUSTICS_TRUSTED_PROXIES (JSON list) to its address.
#
# Nothing is shared on disk: the API and the workers keep every job's files in the bucket
# of the SeaweedFS service (S3), each worker designs in its own scratch folder. Workers on
# other machines need only REDIS_URL, EDIBLE_CAUSTICS_STORAGE_URL and the AWS_* lines below,
# pointed at addresses they can reach (README, "Scaling out").
x-s3: &s3
  EDIBLE_CAUSTICS_STORAGE_URL: s3://edible-caustics/jobs
  AWS_ENDPOINT_URL: http://seaweedfs:8333
  AWS_DEFAULT_REGION: us-east-1
  # presigned download links are signed for the address browsers use
  EDIBLE_CAUSTICS_S3_PUBLIC_URL: http://localhost:8333

# each service's command runs after the secrets are read into its environment
x-with-secrets: &with-secrets
  entrypoint:
    - /bin/sh
    - -c
    - |
      . /secrets/env
      export REDIS_URL="redis://:$$REDIS_PASSWORD@redis:6379/0" REDISCLI_AUTH="$$REDIS_PASSWORD"
      export AWS_ACCESS_KEY_ID="$$S3_ACCESS_KEY" AWS_SECRET_ACCESS_KEY="$$S3_SECRET_KEY"
      exec "$$@"
    - --

services:
  secrets:
    image: edible-caustics:latest
    command: ["python", "-m", "app.core.secrets_env", "/secrets/env"]
    user: root
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:-}
      S3_ACCESS_KEY: ${S3_ACCESS_KEY:-}
      S3_SECRET_KEY: ${S3_SECRET_KEY:-}
      S3_ADMIN_ACCESS_KEY: ${S3_ADMIN_ACCESS_KEY:-}
      S3_ADMIN_SECRET_KEY: ${S3_ADMIN_SECRET_KEY:-}
      EDIBLE_CAUSTICS_SECRET_KEY: ${EDIBLE_CAUSTICS_SECRET_KEY:-}
      EDIBLE_CAUSTICS_METRICS_KEY: ${EDIBLE_CAUSTICS_METRICS_KEY:-}
    volumes:
      - secrets:/secrets
    restart: "no"

  redis:
    image: redis:7-alpine
    <<: *with-secrets
    command: ["sh", "-c", "exec redis-server --appendonly yes --appendfsync everysec --requirepass \"$$REDIS_PASSWORD\""]
    volumes:
      - redis-data:/data
      - secrets:/secrets:ro
    depends_on:
      secrets:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "sh", "-c", ". /secrets/env && REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  seaweedfs:
    build:
      context: .
      target: seaweedfs
    image: edible-caustics-seaweedfs:latest
    # One process: master, volume, filer and the S3 gateway. Two identities: "caustics"
    # (the API's and the workers') may read, write and list the edible-caustics bucket and
    # nothing else; "admin" is used only by the one-off bucket step. Inside the compose
    # network only (no ports published but the S3 port, on the host's loopback, for
    # presigned downloads).
    entrypoint: ["/bin/sh", "-c"]
    command:
      - |
        . /secrets/env
        umask 077
        printf '{"identities":[{"name":"caustics","credentials":[{"accessKey":"%s","secretKey":"%s"}],"actions":["Read:edible-caustics","Write:edible-caustics","List:edible-caustics","Tagging:edible-caustics"]},{"name":"admin","credentials":[{"accessKey":"%s","secretKey":"%s"}],"actions":["Admin","Read","Write","List","Tagging"]}]}' "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY" "$$S3_ADMIN_ACCESS_KEY" "$$S3_ADMIN_SECRET_KEY" > /data/s3.json
        exec weed server -dir=/data -ip=seaweedfs -ip.bind=0.0.0.0 -filer -s3 \
          -s3.port=8333 -s3.config=/data/s3.json -s3.port.iceberg=0 -s3.port.lance=0 \
          -master.volumeSizeLimitMB=1024
    ports:
      - "127.0.0.1:8333:8333"
    volumes:
      - s3-data:/data
      - secrets:/secrets:ro
    depends_on:
      secrets:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 8333), 3)"]
      interval: 5s
      timeout: 5s
      retries: 24
    restart: unless-stopped

  # The operator's step, once: the bucket exists before the API and the workers start.
  bucket:
    image: edible-caustics:latest
    entrypoint: ["/bin/sh", "-c", ". /secrets/env && AWS_ACCESS_KEY_ID=\"$$S3_ADMIN_ACCESS_KEY\" AWS_SECRET_ACCESS_KEY=\"$$S3_ADMIN_SECRET_KEY\" exec python -m core.storage --create-bucket"]
    environment:
      <<: *s3
    volumes:
      - secrets:/secrets:ro
    depends_on:
      seaweedfs:
        condition: service_healthy
    restart: on-failure

  api:
    build:
      context: .
      target: app
    image: edible-caustics:latest
    <<: *with-secrets
    command: ["uvicorn", "app.main:app", "--host", "0.0.0.0", "--port", "8000", "--no-proxy-headers"]
    environment:
      <<: *s3
      EDIBLE_CAUSTICS_TRUSTED_PROXIES: ${EDIBLE_CAUSTICS_TRUSTED_PROXIES:-[]}
    ports:
      - "8000:8000"
    volumes:
      - api-data:/data    # the API keys (keys.json); job files are in the bucket
      - secrets:/secrets:ro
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
    <<: *with-secrets
    command: ["python", "-m", "worker.service", "worker"]
    environment:
      <<: *s3
    depends_on:
      redis:
        condition: service_healthy
      bucket:
        condition: service_completed_successfully
    # The compiled Dr.Jit kernels (~/.drjit) and the engine's geometric tables
    # (~/.cache/edible-caustics, engine/geometry/cache.py) outlive the container: a worker's first
    # design otherwise builds them again (a few seconds: 31.3 s against 28.1 s warm).
    volumes:
      - secrets:/secrets:ro
      - worker-drjit:/home/caustics/.drjit
      - worker-cache:/home/caustics/.cache
    # A warm shutdown waits for the running design; give it time before SIGKILL (the job
    # is then re-queued and resumes, on any worker, from its checkpoint in the bucket).
    stop_grace_period: 2m
    restart: unless-stopped

volumes:
  secrets:
  redis-data:
  s3-data:
  api-data:
  worker-drjit:
  worker-cache:
