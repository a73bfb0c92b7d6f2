# Ingress isolation (needs a CNI that enforces NetworkPolicy: Calico, Cilium, ...; on one that does
# not, e.g. plain flannel, these objects are accepted and silently do nothing).
#  - Redis: only the API and worker pods of this namespace, only on 6379. Anything that can talk to
#    the broker can inject a Celery task, so nothing else may (the password is the second lock).
#  - API: REST 8000 from anywhere (clients, ingress controllers, Prometheus); no other port.
#  - gRPC: 50051 from anywhere (fleet loggers), the ops port 9090 (probes, Prometheus) from anywhere.
#  - Workers: no ingress at all (they only connect out, to Redis).
# KEDA's operator needs Redis too: keda-scaledobject.yaml carries its own policy for that.
# tests/deploy/test_deploy.py checks who can reach which pod on which port.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: himo-redis
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: redis
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: redis
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchExpressions:
              - key: app.kubernetes.io/name
                operator: In
                values: ["himo"]
              - key: app.kubernetes.io/component
                operator: In
                values: ["api", "grpc", "worker", "worker-gpu"]
      ports:
        - protocol: TCP
          port: 6379
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: himo-api
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: api
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: api
  policyTypes: ["Ingress"]
  ingress:
    - ports:                    # no `from`: any source, this port only
        - protocol: TCP
          port: 8000
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: himo-grpc
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: grpc
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: grpc
  policyTypes: ["Ingress"]
  ingress:
    - ports:                    # no `from`: any source, these two ports only
        - protocol: TCP
          port: 50051
        - protocol: TCP
          port: 9090
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: himo-workers
  labels:
    app.kubernetes.io/name: himo
spec:
  podSelector:
    matchExpressions:
      - key: app.kubernetes.io/name
        operator: In
        values: ["himo"]
      - key: app.kubernetes.io/component
        operator: In
        values: ["worker", "worker-gpu"]
  policyTypes: ["Ingress"]
  ingress: []                   # deny all
