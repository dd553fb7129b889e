# CPU-based autoscaling of the lcd Deployment: the service is CPU-bound (ONNX sessions, FAISS).
# Needs the metrics server; utilization is relative to the container's CPU request.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lcd
  labels:
    app.kubernetes.io/name: lcd
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: lcd
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300    # a pod warms up for tens of seconds: do not flap
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
