# kubectl apply -k deploy/k8s         (namespace: kubectl apply -k ... -n NS, or set `namespace:` below)
# kubectl kustomize deploy/k8s        (render only)
#
# Deliberately NOT in resources (tests/deploy/test_deploy.py checks that every other file is listed):
#   secret-example.yaml      placeholder API keys, Redis password, gRPC certificate: create the
#                            Secrets himo-api-keys, himo-redis, himo-grpc-tls yourself (README)
#   keda-scaledobject.yaml   needs the KEDA CRDs
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# namespace: himo
labels:
  - pairs:
      app.kubernetes.io/part-of: himo
    includeSelectors: false
resources:
  - configmap.yaml
  - networkpolicy.yaml
  - redis.yaml
  - api.yaml
  - api-pdb.yaml
  - grpc.yaml
  - worker.yaml
  - worker-gpu.yaml
  - worker-hpa.yaml
# Point the images at your registry: kustomize edit set image himo-api=REGISTRY/himo-api:TAG
images:
  - name: himo-api
    newTag: "0.2.0"
  - name: himo-worker
    newTag: "0.2.0"
  - name: himo-worker-gpu
    newTag: "0.2.0"
