# EXAMPLE ONLY - NOT listed in kustomization.yaml, and every value below is a PLACEHOLDER.
# Create the three Secrets yourself with real values instead of applying this file as it is
# (deploy/README.md, "Kubernetes"). Without them the pods do not start, on purpose:
#   himo-api-keys   API and gRPC pods: CreateContainerConfigError (no API without keys)
#   himo-redis      Redis, API, gRPC and worker pods: CreateContainerConfigError (no Redis without a password)
#   himo-grpc-tls   gRPC pods: ContainerCreating, "secret not found" (no plaintext gRPC)
#
# API keys (comma-separated; clients send one as `X-API-Key: KEY` or `Authorization: Bearer KEY`):
#   kubectl create secret generic himo-api-keys \
#     --from-literal=HIMO_API_KEYS="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')"
apiVersion: v1
kind: Secret
metadata:
  name: himo-api-keys
  labels:
    app.kubernetes.io/name: himo
type: Opaque
stringData:
  HIMO_API_KEYS: "REPLACE-ME-with-a-random-key,REPLACE-ME-second-key-for-rotation"
---
# Redis password: redis.yaml passes it to `redis-server --requirepass` (and to redis-cli for the
# probes, as REDISCLI_AUTH); api.yaml, grpc.yaml, worker.yaml and worker-gpu.yaml build
# HIMO_REDIS_URL=redis://:PASSWORD@redis:6379/0 from it. It goes into a URL unescaped: use hex.
#   kubectl create secret generic himo-redis \
#     --from-literal=HIMO_REDIS_PASSWORD="$(python3 -c 'import secrets; print(secrets.token_hex(32))')"
apiVersion: v1
kind: Secret
metadata:
  name: himo-redis
  labels:
    app.kubernetes.io/name: himo
type: Opaque
stringData:
  HIMO_REDIS_PASSWORD: "REPLACE-ME-with-64-hex-characters"
---
# gRPC server certificate, mounted read-only at /etc/himo/grpc-tls in the gRPC pods (grpc.yaml)
# (HIMO_GRPC_TLS_CERT / HIMO_GRPC_TLS_KEY in configmap.yaml point at tls.crt / tls.key):
#   kubectl create secret tls himo-grpc-tls --cert=server.crt --key=server.key
# Mutual TLS (client certificates required): add the client CA as ca.crt and set
# HIMO_GRPC_TLS_CLIENT_CA=/etc/himo/grpc-tls/ca.crt in configmap.yaml:
#   kubectl create secret generic himo-grpc-tls --type=kubernetes.io/tls \
#     --from-file=tls.crt=server.crt --from-file=tls.key=server.key --from-file=ca.crt=client-ca.crt
apiVersion: v1
kind: Secret
metadata:
  name: himo-grpc-tls
  labels:
    app.kubernetes.io/name: himo
type: kubernetes.io/tls
stringData:
  tls.crt: "REPLACE-ME-with-the-PEM-certificate-chain"
  tls.key: "REPLACE-ME-with-the-PEM-private-key"
  ca.crt: "REPLACE-ME-with-the-PEM-client-CA-bundle-(mutual-TLS-only)"
