# Scale out on CPU: a busy replica has all its workers solving, so CPU utilisation is the
# load signal (queue depth is exported at /metrics as raceline_queue_depth for a custom metric).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: raceline
  labels:
    app.kubernetes.io/name: raceline
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: raceline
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
    scaleDown:
      stabilizationWindowSeconds: 300
