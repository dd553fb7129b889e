# REST (http) and gRPC (grpc) of the lcd Deployment's pods.
#
# A ClusterIP Service balances connections, not requests: a gRPC channel (one HTTP/2
# connection) stays on one pod. Spread gRPC calls with a mesh or an ingress that speaks
# HTTP/2 to the pods (appProtocol below tells them), or client-side balancing over a
# headless Service.
apiVersion: v1
kind: Service
metadata:
  name: lcd
  labels:
    app.kubernetes.io/name: lcd
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lcd
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c    # gRPC: HTTP/2 over cleartext
