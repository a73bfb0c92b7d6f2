# Scale the CPU workers on CPU utilisation (relative to the 1-CPU request). A busy worker runs one
# task at a time, so CPU is only a proxy for queue depth: keda-scaledobject.yaml shows scaling on
# the Redis queue length instead (needs KEDA). Never let an HPA and a KEDA ScaledObject target the
# same Deployment.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: himo-worker
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: worker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: himo-worker
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # Scale down slowly: every removed pod first finishes its task (warm shutdown, up to 600 s).
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
