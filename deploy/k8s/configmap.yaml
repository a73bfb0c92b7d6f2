# Settings shared by the API and the workers (envFrom). Editing it does not restart pods:
#   kubectl apply -k deploy/k8s && kubectl rollout restart deployment/himo-api deployment/himo-worker
# Nothing secret here (tests/deploy/test_deploy.py checks it): the Redis URL carries the password, so the
# pods build HIMO_REDIS_URL from the Secret himo-redis; HIMO_API_KEYS comes from himo-api-keys.
apiVersion: v1
kind: ConfigMap
metadata:
  name: himo-config
  labels:
    app.kubernetes.io/name: himo
data:
  HIMO_MAX_BODY_BYTES: "536870912"        # 512 MiB per upload
  HIMO_BLOB_TTL_S: "3600"
  HIMO_RESULT_TTL_S: "86400"
  # Celery: an unacknowledged task (its worker was SIGKILLed, OOM-killed, lost its node) is
  # redelivered once it is older than the visibility timeout; workers sweep for such tasks every
  # HIMO_RESTORE_INTERVAL_S. So a killed worker's stage resumes on another worker within
  # 300 + 10 = 310 s of when it started. The visibility timeout must exceed the task time limit
  # (with a margin), or a task still running would be handed out a second time: raise both
  # together for long scenes (deploy/README.md). The worker's terminationGracePeriodSeconds (600)
  # must exceed the time limit too: a scale-down or drain lets the running task finish.
  HIMO_TASK_TIME_LIMIT_S: "240"
  HIMO_VISIBILITY_TIMEOUT_S: "300"
  HIMO_RESTORE_INTERVAL_S: "10"
  # A worker idle this long while its queues hold tasks restarts its Celery process (its consumer
  # no longer takes work); the API sends again an accepted item that no queued or unacknowledged
  # task names and no stage runs, after two looks this far apart (services/README.md).
  HIMO_CONSUMER_STALL_S: "60"
  HIMO_RECONCILE_INTERVAL_S: "60"
  HIMO_WORKER_READY_FILE: "/tmp/himo-worker-ready"
  # Slow clients: seconds to send the request headers / between body reads.
  HIMO_HEADER_TIMEOUT_S: "15"
  # /metrics, /docs and /openapi.json need an API key too (Prometheus: see api.yaml).
  HIMO_PROTECT_OPS: "1"
  # gRPC over TLS with the certificate of the Secret himo-grpc-tls, mounted by grpc.yaml. Mutual
  # TLS: add ca.crt to that Secret and uncomment the next line.
  HIMO_GRPC_TLS_CERT: "/etc/himo/grpc-tls/tls.crt"
  HIMO_GRPC_TLS_KEY: "/etc/himo/grpc-tls/tls.key"
  # HIMO_GRPC_TLS_CLIENT_CA: "/etc/himo/grpc-tls/ca.crt"
  HIMO_GRPC_REFLECTION: "0"
  # Server-side batch input: mount a volume at /data in api.yaml and worker.yaml (see README), then
  # HIMO_DATA_ROOTS: "/data"
