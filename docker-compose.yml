# HiMo on one machine: Redis (broker + job store), the API (REST :8000, gRPC :50051) and Celery workers.
#
#   mkdir -p data                      # scenes for server-side batch jobs (mounted read-only at /data)
#   export HIMO_REDIS_PASSWORD=$(python3 -c 'import secrets; print(secrets.token_hex(32))')   # required
#   docker compose up -d --build       # or: HIMO_API_KEYS=key1,key2 docker compose up -d --build
#   curl -s localhost:8000/readyz      # 200 once Redis is up and a worker consumes each queue
#   docker compose --profile gpu up -d worker-gpu    # optional GPU worker for himo.flow (NVIDIA toolkit)
#
# Ports are published on 127.0.0.1 unless HIMO_BIND_ADDR says otherwise (auth is off unless
# HIMO_API_KEYS is set in the shell that runs compose). Redis requires HIMO_REDIS_PASSWORD (compose
# refuses to start without it), is not published on the host, and runs with appendfsync always and
# maxmemory + noeviction, as the recovery tests do. No secret is written in this file or in
# deploy/compose.env. See deploy/README.md.
# Only keys of the Compose specification that deploy/compose-spec/compose_spec.json knows are used
# (tests/deploy/test_deploy.py validates this file against it).

services:
  redis:
    image: redis:7
    # no `ports:` on purpose: only the services of this project reach Redis
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "always",
              "--auto-aof-rewrite-min-size", "1gb", "--maxmemory", "2gb", "--maxmemory-policy", "noeviction",
              "--requirepass", "${HIMO_REDIS_PASSWORD:?set HIMO_REDIS_PASSWORD - see deploy/README.md}"]
    environment:
      REDISCLI_AUTH: "${HIMO_REDIS_PASSWORD:?set HIMO_REDIS_PASSWORD - see deploy/README.md}"   # redis-cli in the health check
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 10s
    stop_grace_period: 60s
    deploy:
      resources:
        limits:
          memory: 4g      # maxmemory 2gb + headroom for the AOF rewrite fork
    restart: unless-stopped

  api:
    build:
      context: .
      dockerfile: deploy/Dockerfile.api
    image: himo-api:0.2.0
    # Redis: HIMO_REDIS_URL from the environment, not --redis-url (the URL carries the password)
    command: ["himo", "serve", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "50051"]
    env_file: deploy/compose.env
    environment:
      HIMO_REDIS_URL: "redis://:${HIMO_REDIS_PASSWORD:?set HIMO_REDIS_PASSWORD - see deploy/README.md}@redis:6379/0"
      # no value: passed through from the shell running compose, left unset (auth off) otherwise
      HIMO_API_KEYS:
      # gRPC over TLS (optional here): mount the PEM files, e.g. `- ./tls:/etc/himo/grpc-tls:ro`
      # under volumes, and set HIMO_GRPC_TLS_CERT=/etc/himo/grpc-tls/tls.crt and
      # HIMO_GRPC_TLS_KEY=/etc/himo/grpc-tls/tls.key (+ HIMO_GRPC_TLS_CLIENT_CA for mutual TLS).
    ports:
      - "${HIMO_BIND_ADDR:-127.0.0.1}:8000:8000"
      - "${HIMO_BIND_ADDR:-127.0.0.1}:50051:50051"
    volumes:
      - ./data:/data:ro
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import sys,urllib.request; r=urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3); sys.exit(0 if r.status == 200 else 1)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 30s
    restart: unless-stopped

  worker:
    build:
      context: .
      dockerfile: deploy/Dockerfile.worker
    image: himo-worker:0.2.0
    # himo.autolabel: the autolabel jobs (one long task per scene, a queue of its own so that they
    # never sit in front of the short CPU stages; a dedicated worker: --queues himo.autolabel)
    command: ["himo", "worker", "--queues", "himo.cpu,himo.flow,himo.autolabel", "--concurrency", "1"]
    env_file: deploy/compose.env
    environment:
      HIMO_REDIS_URL: "redis://:${HIMO_REDIS_PASSWORD:?set HIMO_REDIS_PASSWORD - see deploy/README.md}@redis:6379/0"
      OMP_NUM_THREADS: "2"          # = the CPU limit below
    volumes:
      - ./data:/data:ro
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import os,sys,time; p=os.environ.get('HIMO_WORKER_READY_FILE','/tmp/himo-worker-ready'); a=float(sys.argv[1]) if len(sys.argv)>1 else 30.0; sys.exit(0 if os.path.exists(p) and time.time()-os.path.getmtime(p)<a else 1)", "30"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 120s
    # SIGTERM = Celery warm shutdown: let the running task finish (> HIMO_TASK_TIME_LIMIT_S).
    stop_signal: SIGTERM
    stop_grace_period: 600s
    deploy:
      replicas: 2          # or: docker compose up -d --scale worker=N
      resources:
        limits:
          cpus: "2"
          memory: 6g
    restart: unless-stopped

  # GPU worker for the scene-flow queue only: one process per GPU, pinned with device_ids and
  # CUDA_VISIBLE_DEVICES. Started only with `--profile gpu`; the image is the CUDA build of torch.
  worker-gpu:
    profiles: ["gpu"]
    build:
      context: .
      dockerfile: deploy/Dockerfile.worker
      args:
        HIMO_EXTRAS: "service,torch"
        TORCH_INDEX_URL: ""
    image: himo-worker-gpu:0.2.0
    command: ["himo", "worker", "--queues", "himo.flow", "--concurrency", "1"]
    env_file: deploy/compose.env
    environment:
      HIMO_REDIS_URL: "redis://:${HIMO_REDIS_PASSWORD:?set HIMO_REDIS_PASSWORD - see deploy/README.md}@redis:6379/0"
      CUDA_VISIBLE_DEVICES: "0"
    volumes:
      - ./data:/data:ro
    read_only: true
    tmpfs:
      - /tmp
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import os,sys,time; p=os.environ.get('HIMO_WORKER_READY_FILE','/tmp/himo-worker-ready'); a=float(sys.argv[1]) if len(sys.argv)>1 else 30.0; sys.exit(0 if os.path.exists(p) and time.time()-os.path.getmtime(p)<a else 1)", "30"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 180s
    stop_signal: SIGTERM
    stop_grace_period: 600s
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["0"]
              capabilities: [gpu]
    restart: unless-stopped

volumes:
  redis-data: {}
