# Voluntary disruptions (node drains, upgrades) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: a2r-server
  labels:
    app.kubernetes.io/name: a2r-server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: a2r-server
