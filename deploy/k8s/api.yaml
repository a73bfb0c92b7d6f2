# HiMo API: REST (FastAPI, :8000) and gRPC (:50051) in one process.
#  - liveness  /healthz: the process only (never restart pods because Redis or a worker is down)
#  - readiness /readyz:  503 unless Redis is reachable, a worker consumes each queue and the
#    estimator is loaded; unready pods leave the Service endpoints.
#  - gRPC implements grpc.health.v1 with service "" tied to readiness, so a native probe
#      readinessProbe: {grpc: {port: 50051}}
#    can replace the httpGet one (one readiness probe per container; never use it for liveness).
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
          image: himo-api:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["himo"]
          args: ["serve", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "50051",
                 "--redis-url", "$(HIMO_REDIS_URL)"]
          ports:
            - name: http
              containerPort: 8000
            - name: grpc
              containerPort: 50051
          envFrom:
            - configMapRef:
                name: himo-config
          env:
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
# REST and gRPC. gRPC runs over long-lived HTTP/2 connections, which a ClusterIP Service balances
# per connection, not per call: clients should open several channels or use an L7 proxy/mesh.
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
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
