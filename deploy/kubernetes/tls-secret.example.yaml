# An EXAMPLE: the TLS Secret that deployment.yaml mounts at /etc/lcd/tls. Make it from your files instead:
#   kubectl create secret tls lcd-tls --cert=server.crt --key=server.key
#   kubectl patch secret lcd-tls -p '{"data": {"ca.crt": "'$(base64 -w0 client-ca.crt)'"}}'   # mutual TLS only
# (cert-manager can issue and renew it: a Certificate with secretName lcd-tls). Never commit real keys.
apiVersion: v1
kind: Secret
metadata:
  name: lcd-tls
  labels:
    app.kubernetes.io/name: lcd
type: kubernetes.io/tls
stringData:
  tls.crt: |
    -----BEGIN CERTIFICATE-----
    CHANGE-ME (PEM certificate chain of the server: LCD_TLS_CERT)
    -----END CERTIFICATE-----
  tls.key: |
    -----BEGIN PRIVATE KEY-----
    CHANGE-ME (PEM private key of tls.crt: LCD_TLS_KEY)
    -----END PRIVATE KEY-----
  ca.crt: |
    -----BEGIN CERTIFICATE-----
    CHANGE-ME (only for mutual TLS: the CA of the client certificates, LCD_TLS_CLIENT_CA)
    -----END CERTIFICATE-----
