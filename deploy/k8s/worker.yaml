# CPU Celery workers: queues himo.cpu (ground removal, compensation, metrics), himo.flow (scene
# flow on the CPU) and himo.autolabel (autolabel jobs: one long task per scene, on a queue of their
# own so that they never sit in front of the short CPU stages). One task at a time per pod (--concurrency 1); scale with pods (worker-hpa.yaml).
# No `replicas:` here on purpose: the HorizontalPodAutoscaler owns the count, and a replicas field
# would reset it on every `kubectl apply`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: himo-worker
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: worker
spec:
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: himo
        app.kubernetes.io/component: worker
    spec:
      automountServiceAccountToken: false
      # SIGTERM = Celery warm shutdown: the running task finishes first. Must exceed
      # HIMO_TASK_TIME_LIMIT_S (configmap.yaml); tests/deploy/test_deploy.py checks it.
      terminationGracePeriodSeconds: 600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: himo-worker:0.2.0
          imagePullPolicy: IfNotPresent
          command: ["himo"]
          args: ["worker", "--queues", "himo.cpu,himo.flow,himo.autolabel", "--concurrency", "1"]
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
            # one BLAS/torch thread pool sized to the CPU limit, not to the node's cores
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: limits.cpu
                  divisor: "1"
          # The worker child touches HIMO_WORKER_READY_FILE every 5 s once its estimator is loaded.
          # Ready: touched < 30 s ago. Startup: up to 10 min to load the estimator. Liveness: not
          # touched for 300 s means the child is wedged (the touch runs beside the task).
          startupProbe:
            exec:
              command: ["python", "-c", "import os,sys,time; p=os.environ.get('HIMO_WORKER_READY_FILE','/tmp/himo-worker-ready'); a=float(sys.argv[1]) if len(sys.argv)>1 else 30.0; sys.exit(0 if os.path.exists(p) and time.time()-os.path.getmtime(p)<a else 1)", "30"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: ["python", "-c", "import os,sys,time; p=os.environ.get('HIMO_WORKER_READY_FILE','/tmp/himo-worker-ready'); a=float(sys.argv[1]) if len(sys.argv)>1 else 30.0; sys.exit(0 if os.path.exists(p) and time.time()-os.path.getmtime(p)<a else 1)", "30"]
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            exec:
              command: ["python", "-c", "import os,sys,time; p=os.environ.get('HIMO_WORKER_READY_FILE','/tmp/himo-worker-ready'); a=float(sys.argv[1]) if len(sys.argv)>1 else 30.0; sys.exit(0 if os.path.exists(p) and time.time()-os.path.getmtime(p)<a else 1)", "300"]
            periodSeconds: 30
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 3Gi
            limits:
              cpu: "2"
              memory: 6Gi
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
            sizeLimit: 4Gi
