# Settings shared by the API and the workers (envFrom). Editing it does not restart pods:
#   kubectl apply -k deploy/k8s && kubectl rollout restart deployment/himo-api deployment/himo-worker
apiVersion: v1
kind: ConfigMap
metadata:
  name: himo-config
  labels:
    app.kubernetes.io/name: himo
data:
  # the Service of redis.yaml in the same namespace
  HIMO_REDIS_URL: "redis://redis:6379/0"
  HIMO_MAX_BODY_BYTES: "536870912"        # 512 MiB per upload
  HIMO_BLOB_TTL_S: "3600"
  HIMO_RESULT_TTL_S: "86400"
  # Celery: an unacknowledged task is redelivered only after the visibility timeout, so it must
  # exceed the task time limit (and a shorter one recovers sooner after a worker is killed).
  # The worker's terminationGracePeriodSeconds (600) must exceed the task time limit: a scale-down
  # or drain then lets the running task finish (SIGTERM = Celery warm shutdown).
  HIMO_VISIBILITY_TIMEOUT_S: "1800"
  HIMO_TASK_TIME_LIMIT_S: "540"
  HIMO_WORKER_READY_FILE: "/tmp/himo-worker-ready"
  # Server-side batch input: mount a volume at /data in api.yaml and worker.yaml (see README), then
  # HIMO_DATA_ROOTS: "/data"
