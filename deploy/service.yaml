# Two Services. gRPC keeps one HTTP/2 connection open and sends every call down it, so a
# ClusterIP Service balances connections, not requests: one client talks to one pod.
# - `a2r-server` (ClusterIP): simple, fine for many clients (each lands on some pod).
# - `a2r-server-headless` (no cluster IP): DNS returns every ready pod, for clients that balance
#   per call themselves (gRPC's round_robin policy with a dns:/// target), or put an L7 proxy
#   that speaks HTTP/2 (Envoy, Linkerd, an ingress with gRPC support) in front of it.
apiVersion: v1
kind: Service
metadata:
  name: a2r-server
  labels:
    app.kubernetes.io/name: a2r-server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: a2r-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
---
apiVersion: v1
kind: Service
metadata:
  name: a2r-server-headless
  labels:
    app.kubernetes.io/name: a2r-server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: a2r-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
