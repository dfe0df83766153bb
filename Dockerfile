# One image for the API and the worker (compose runs it twice with different commands).
# Debian bookworm ships libLLVM 19, which Dr.Jit's LLVM backend needs (16+; 14/15 fail).
FROM python:3.11-slim-bookworm

# On arm64: --build-arg DRJIT_LIBLLVM_PATH=/usr/lib/aarch64-linux-gnu/libLLVM-19.so
ARG DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    DRJIT_LIBLLVM_PATH=${DRJIT_LIBLLVM_PATH} \
    EDIBLE_CAUSTICS_STORAGE_DIR=/data/storage

RUN apt-get update \
 && apt-get install -y --no-install-recommends libllvm19 \
 && rm -rf /var/lib/apt/lists/* \
 && test -e "$DRJIT_LIBLLVM_PATH"

WORKDIR /app
# Dependencies first so code changes do not reinstall them.
COPY pyproject.toml README.md ./
RUN mkdir -p app worker && touch app/__init__.py worker/__init__.py \
 && pip install . && pip uninstall -y edible-caustics
COPY app ./app
COPY worker ./worker
COPY frontend ./frontend
RUN pip install --no-deps . \
 && useradd --create-home --uid 1000 caustics \
 && mkdir -p /data/storage && chown -R caustics /data

USER caustics
VOLUME ["/data"]
EXPOSE 8000
# The worker service overrides this with `python -m worker.service worker`.
CMD ["uvicorn", "app.main:app", "--host", "0.0.0.0", "--port", "8000", "--proxy-headers"]
