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
# KEDA's operator connects to Redis from its own namespace: replace NAMESPACE in the address.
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
