# Redis 7: Celery broker and job/result store.
#  - Password (requirepass) from the Secret himo-redis; only the API and worker pods may connect
#    (networkpolicy.yaml). Not reachable from outside the cluster: ClusterIP Services only.
#  - AOF with appendfsync always, on a PersistentVolumeClaim: every acknowledged write (a queued
#    job, a finished stage) is on disk before Redis answers, the setting the recovery tests
#    (services/devcluster.py) run with. everysec could lose the last second on a node crash.
#  - maxmemory 2gb with noeviction: a full Redis refuses writes (the API answers 503 +
#    Retry-After) instead of silently evicting jobs. maxmemory stays well under the memory limit:
#    an AOF rewrite forks, and copy-on-write needs headroom.
apiVersion: v1
kind: Service
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: redis
spec:
  selector:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
# Governing (headless) Service of the StatefulSet: stable DNS name redis-0.redis-headless.
apiVersion: v1
kind: Service
metadata:
  name: redis-headless
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: redis
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: redis
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: redis
spec:
  serviceName: redis-headless
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: himo
        app.kubernetes.io/component: redis
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60   # SIGTERM: Redis fsyncs the AOF and exits
      securityContext:
        runAsNonRoot: true
        runAsUser: 999                    # the redis user of the official image
        runAsGroup: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7
          imagePullPolicy: IfNotPresent
          # $(HIMO_REDIS_PASSWORD) is expanded by the kubelet from env below; Redis replaces its
          # process title, so the password does not show in `ps`.
          args: ["redis-server", "--appendonly", "yes", "--appendfsync", "always",
                 "--auto-aof-rewrite-min-size", "1gb", "--maxmemory", "2gb", "--maxmemory-policy", "noeviction", "--dir", "/data",
                 "--requirepass", "$(HIMO_REDIS_PASSWORD)"]
          env:
            - name: HIMO_REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: himo-redis          # see secret-example.yaml; required on purpose
                  key: HIMO_REDIS_PASSWORD
            # redis-cli (the readiness probe, kubectl exec) authenticates with REDISCLI_AUTH
            - name: REDISCLI_AUTH
              value: "$(HIMO_REDIS_PASSWORD)"
          ports:
            - name: redis
              containerPort: 6379
          startupProbe:
            tcpSocket:
              port: redis
            periodSeconds: 5
            failureThreshold: 24
          # A large AOF takes time to load; Redis answers -LOADING meanwhile, so readiness waits
          # for PONG while liveness only checks the socket.
          readinessProbe:
            exec:
              command: ["sh", "-c", "redis-cli ping | grep -q PONG"]
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
          resources:
            requests:
              cpu: 250m
              memory: 2560Mi
            limits:
              cpu: "1"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: himo
          app.kubernetes.io/component: redis
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
