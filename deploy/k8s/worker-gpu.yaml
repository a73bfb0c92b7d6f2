# GPU worker EXAMPLE: scene flow only (--queues himo.flow), one process per GPU. Kubernetes' NVIDIA
# device plugin exposes exactly the requested GPU to the container, so CUDA_VISIBLE_DEVICES is not
# set here (on a bare multi-GPU host run one worker per GPU with CUDA_VISIBLE_DEVICES=i instead).
# Image: deploy/Dockerfile.worker built with --build-arg TORCH_INDEX_URL= (torch's CUDA build).
# replicas: 0 so that `kubectl apply -k` is harmless on clusters without GPU nodes: scale it up
# (kubectl scale deployment/himo-worker-gpu --replicas=N) or let KEDA do it (keda-scaledobject.yaml;
# then delete the replicas line).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: himo-worker-gpu
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: worker-gpu
spec:
  replicas: 0
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 0                 # GPUs are scarce: replace pods in place
      maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: worker-gpu
  template:
    metadata:
      labels:
        app.kubernetes.io/name: himo
        app.kubernetes.io/component: worker-gpu
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # GPU nodes usually carry this taint; add a nodeSelector for your GPU node pool if needed.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: worker
          image: himo-worker-gpu:0.2.0
          imagePullPolicy: IfNotPresent
          command: ["himo"]
          args: ["worker", "--queues", "himo.flow", "--concurrency", "1"]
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
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: limits.cpu
                  divisor: "1"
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
              cpu: "2"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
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
            sizeLimit: 8Gi
