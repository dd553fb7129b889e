# An EXAMPLE: copy it, replace every CHANGE-ME, and apply the copy (never commit real values).
#   kubectl create secret generic lcd-secrets \
#     --from-literal=submap-store='postgresql://lcd:<password>@<host>:5432/lcd' \
#     --from-literal=api-keys="$(openssl rand -hex 24)"
# does the same without a file.
apiVersion: v1
kind: Secret
metadata:
  name: lcd-secrets
  labels:
    app.kubernetes.io/name: lcd
type: Opaque
stringData:
  submap-store: "postgresql://lcd:CHANGE-ME@postgres.CHANGE-ME.svc.cluster.local:5432/lcd"   # LCD_SUBMAP_STORE
  api-keys: "CHANGE-ME"                                                                         # LCD_API_KEYS, comma-separated
