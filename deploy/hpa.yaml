# Segment is CPU-bound (the model worker): scale on CPU. 70 % of the 2-CPU request leaves headroom
# for a burst while a new pod loads its model (~seconds).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: skupatch
  labels: {app.kubernetes.io/name: skupatch}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: skupatch}
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
