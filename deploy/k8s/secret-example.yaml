# EXAMPLE ONLY - NOT listed in kustomization.yaml, and the value below is a PLACEHOLDER.
# The API Deployment requires a Secret named himo-api-keys with key HIMO_API_KEYS (comma-separated
# API keys; clients send one as `X-API-Key: KEY` or `Authorization: Bearer KEY`). Create it with a
# real random key instead of applying this file as it is:
#
#   kubectl create secret generic himo-api-keys \
#     --from-literal=HIMO_API_KEYS="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')"
#
# Until it exists the API pods stay in CreateContainerConfigError (on purpose: no API without keys).
apiVersion: v1
kind: Secret
metadata:
  name: himo-api-keys
  labels:
    app.kubernetes.io/name: himo
type: Opaque
stringData:
  HIMO_API_KEYS: "REPLACE-ME-with-a-random-key,REPLACE-ME-second-key-for-rotation"
