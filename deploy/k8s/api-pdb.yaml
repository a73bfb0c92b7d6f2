# Keep one API pod through voluntary disruptions (node drains, cluster upgrades).
# AlwaysAllow: unready pods (e.g. /readyz 503 while Redis or the workers are down) may still be
# evicted, so an outage elsewhere cannot block a node drain.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: himo-api
  labels:
    app.kubernetes.io/name: himo
    app.kubernetes.io/component: api
spec:
  minAvailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: himo
      app.kubernetes.io/component: api
