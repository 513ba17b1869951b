# Voluntary disruptions (node drains, upgrades) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: skupatch
  labels: {app.kubernetes.io/name: skupatch}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: skupatch}
