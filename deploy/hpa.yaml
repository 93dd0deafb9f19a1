# Scale on CPU: scoring is CPU-bound, so busy pods are what more replicas relieve. With the
# Prometheus adapter installed, a2r_in_flight_requests or a2r_queued_jobs (server metrics) are
# more direct signals; add them as Pods metrics. Scale-down waits 5 minutes, so a planner's
# burst of rollouts does not flap the replica count.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: a2r-server
  labels:
    app.kubernetes.io/name: a2r-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: a2r-server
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
