# HiMo API: REST (FastAPI, :8000). gRPC is served by its own Deployment (grpc.yaml), so this
# process only decodes, enqueues and answers (`--grpc-port -1`).
#  - liveness  /healthz: the process only (never restart pods because Redis or a worker is down)
#  - readiness /readyz:  503 unless Redis is reachable, a worker consumes each queue and the
#    estimator is loaded; unready pods leave the Service endpoints.
#  - Secrets: HIMO_API_KEYS (himo-api-keys) and the Redis password (himo-redis): see
#    secret-example.yaml. Ingress: networkpolicy.yaml.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: himo-api
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: api
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: himo
        app.kubernetes.io/component: api
      # HIMO_PROTECT_OPS=1: /metrics needs an API key, so the scrape job must send one
      # (Prometheus scrape config: authorization: {credentials_file: ...}).
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: himo
                    app.kubernetes.io/component: api
      containers:
        - name: api
          image: himo-api:0.2.0
          imagePullPolicy: IfNotPresent
          command: ["himo"]
          # Redis: HIMO_REDIS_URL from env (below), not --redis-url
          args: ["serve", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "-1"]
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: himo-config
          env:
            # HIMO_REDIS_URL carries the password, so it is built here from the Secret himo-redis
            # (never in the ConfigMap, never on the command line, where `ps` would show it)
            - name: HIMO_REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: himo-redis
                  key: HIMO_REDIS_PASSWORD
            - name: HIMO_REDIS_URL
              value: "redis://:$(HIMO_REDIS_PASSWORD)@redis:6379/0"   # the Service of redis.yaml
            - name: HIMO_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: himo-api-keys      # see secret-example.yaml; required on purpose
                  key: HIMO_API_KEYS
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # keep serving while the endpoint removal propagates to kube-proxy / ingresses
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: 250m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 3Gi                  # uploads up to HIMO_MAX_BODY_BYTES (512 MiB)
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
---
# REST. (gRPC: the Service himo-grpc of grpc.yaml.)
apiVersion: v1
kind: Service
metadata:
  name: himo-api
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: api
spec:
  selector:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: 8000
      targetPort: http
