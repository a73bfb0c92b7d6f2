# HiMo gRPC streaming, scaled apart from the REST API: `himo serve --no-rest` (StreamUndistort
# from fleet loggers, unary Undistort). Stream frames are computed in these pods' own thread pool,
# not on the Celery workers (why, with measurements: docs/grpc.md "Where stream frames are
# computed").
#  - Sessions live in Redis (HIMO_GRPC_SESSIONS=redis): a vehicle whose connection lands on another
#    pod (rolling update, crash, node drain, load balancer) resumes with no gap and no duplicate,
#    so pods may come and go; no session affinity is needed.
#  - Probes and metrics on the plain-HTTP ops port 9090 (/healthz, /readyz, /metrics): the gRPC
#    port serves TLS (HIMO_GRPC_TLS_*), which the kubelet's native gRPC probe cannot speak.
#  - Scaled by the HPA below on himo_grpc_active_streams (open streams per pod).
#  - Draining: SIGTERM → health NOT_SERVING, no new streams, open streams get what is being
#    computed and then UNAVAILABLE "reconnect and resume"; clients resume on another pod.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: himo-grpc
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: grpc
spec:
  # no `replicas`: the HPA owns the replica count
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: grpc
  template:
    metadata:
      labels:
        app.kubernetes.io/name: himo
        app.kubernetes.io/component: grpc
      # HIMO_PROTECT_OPS=1: /metrics needs an API key, so the scrape job must send one
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60     # > --grace 30 + preStop 5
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
                    app.kubernetes.io/component: grpc
      containers:
        - name: grpc
          image: himo-api:0.2.0
          imagePullPolicy: IfNotPresent
          command: ["himo"]
          # Redis: HIMO_REDIS_URL from env (below), not --redis-url
          args: ["serve", "--no-rest", "--host", "0.0.0.0", "--grpc-port", "50051", "--ops-port", "9090",
                 "--grace", "30"]
          ports:
            - name: grpc
              containerPort: 50051
            - name: ops
              containerPort: 9090
          envFrom:
            - configMapRef:
                name: himo-config
          env:
            - name: HIMO_REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: himo-redis
                  key: HIMO_REDIS_PASSWORD
            - name: HIMO_REDIS_URL
              value: "redis://:$(HIMO_REDIS_PASSWORD)@redis:6379/0"   # the Service of redis.yaml
            - name: HIMO_GRPC_SESSIONS
              value: "redis"                 # explicit: a pod without Redis must not start
            - name: HIMO_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: himo-api-keys
                  key: HIMO_API_KEYS
          startupProbe:
            httpGet:
              path: /healthz
              port: ops
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: ops
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz                  # grpc.health.v1 SERVING: Redis answers, not draining
              port: ops
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            # rigid on 2 cluster threads: ~0.4-0.8 s per ~120k-point frame and core pair
            # (docs/RESULTS.md), so a pod of 4 CPUs holds about 2 causal 10 Hz streams at 1-2 Hz
            # each; raise requests and the HPA target together
            requests:
              cpu: "4"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            # HIMO_GRPC_TLS_CERT / _KEY (/ _CLIENT_CA) of configmap.yaml point into it
            - name: grpc-tls
              mountPath: /etc/himo/grpc-tls
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
        - name: grpc-tls
          secret:
            secretName: himo-grpc-tls        # see secret-example.yaml; required on purpose
            defaultMode: 0440
---
# gRPC runs over long-lived HTTP/2 connections, which a ClusterIP Service balances per connection,
# not per call: a stream stays on its pod until it ends or the pod drains, and then resumes on
# whichever pod the reconnect lands on (sessions are in Redis). No appProtocol: HTTP/2 over TLS.
apiVersion: v1
kind: Service
metadata:
  name: himo-grpc
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: grpc
spec:
  selector:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: grpc
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: himo-grpc
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: grpc
spec:
  minAvailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: grpc
---
# Scale on open streams per pod (the ops port's gauge himo_grpc_active_streams), which CPU
# utilisation only follows late. A Pods metric needs a custom-metrics adapter that serves it from
# Prometheus (e.g. prometheus-adapter with a rule for himo_grpc_active_streams); without one the
# HPA reports FailedGetPodsMetric and keeps minReplicas.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: himo-grpc
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: grpc
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: himo-grpc
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric:
          name: himo_grpc_active_streams
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 4
          periodSeconds: 60
    # a removed pod drains its streams, which resume elsewhere: scale down gently anyway
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
