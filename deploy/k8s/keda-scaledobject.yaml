# OPTIONAL, needs KEDA (https://keda.sh) and its CRDs installed in the cluster: NOT listed in
# kustomization.yaml (applying it without KEDA fails with "no matches for kind ScaledObject").
#
# Scales the GPU workers on the length of the Celery queue himo.flow, which the Redis transport
# keeps as a Redis list of the same name (default priority). KEDA creates and owns an HPA for the
# target, so the target must not also have worker-hpa.yaml's HPA; remove `replicas: 0` from
# worker-gpu.yaml when this manages it.
#
#   kubectl apply -n NAMESPACE -f deploy/k8s/keda-scaledobject.yaml
#
# KEDA's operator connects to Redis from its own namespace: replace NAMESPACE in the address. It
# authenticates with the Redis password of the Secret himo-redis (TriggerAuthentication below, in
# the same namespace as the Secret), and the last document lets it through networkpolicy.yaml's
# Redis policy: adjust its namespace / pod labels if KEDA is not installed as namespace `keda`.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: himo-worker-gpu
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: worker-gpu
spec:
  scaleTargetRef:
    name: himo-worker-gpu
  minReplicaCount: 0            # no GPU held while himo.flow is empty
  maxReplicaCount: 4            # = the GPUs you can give it
  pollingInterval: 15
  cooldownPeriod: 600           # longer than a task: do not stop a worker that just took one
  triggers:
    - type: redis
      metadata:
        address: redis.NAMESPACE.svc.cluster.local:6379
        listName: himo.flow
        listLength: "2"         # target waiting jobs per worker
        activationListLength: "0"
        databaseIndex: "0"
      authenticationRef:
        name: himo-redis
---
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: himo-redis
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: worker-gpu
spec:
  secretTargetRef:
    - parameter: password
      name: himo-redis
      key: HIMO_REDIS_PASSWORD
---
# The KEDA operator (namespace keda, the Helm chart's labels) may read the queue length on 6379.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: himo-redis-from-keda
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
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: keda
          podSelector:
            matchLabels:
              app.kubernetes.io/name: keda-operator
      ports:
        - protocol: TCP
          port: 6379
