# The reward service. Each pod copies the model directory and the hash-pinned backbones out of
# the a2r-model image (an init container) into an emptyDir, then serves them; the server checks
# every weights file by sha256 at start-up. Probes are Kubernetes' native gRPC probes on
# grpc.health.v1: the server listens at once and reports NOT_SERVING until the model is loaded
# and warm, so the startup probe allows for loading, and readiness takes a pod out of the
# Service while it drains. On SIGTERM the server reports NOT_SERVING, finishes in-flight calls
# (A2R_SHUTDOWN_GRACE_SECONDS, 30 s) and exits 0; terminationGracePeriodSeconds leaves room for
# the preStop pause plus the drain.
# Resources: the server's peak RSS measured on the 300 x 4 VMPC request and 16 concurrent
# clients is 1.14 GB (README, Measured); the limit leaves room for the 64 admitted requests'
# buffers. Inference uses the cores it gets (candle + oneDNN threads); give it whole cores.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: a2r-server
  labels:
    app.kubernetes.io/name: a2r-server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: a2r-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: a2r-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: "/metrics"
    spec:
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        - name: model
          image: a2r-model
          imagePullPolicy: IfNotPresent
          command: ["cp", "-R", "/opt/adapt2reward/models/.", "/models/"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              memory: 256Mi
          volumeMounts:
            - name: models
              mountPath: /models
      containers:
        - name: server
          image: a2r-server
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef:
                name: a2r-server
          # Access control: create a Secret `a2r-auth` with a key `tokens` (one bearer token per
          # line), mount it (a volume `auth` from secretName a2r-auth at /etc/a2r/auth) and set
          #   - name: A2R_AUTH_TOKENS_FILE
          #     value: /etc/a2r/auth/tokens
          # The gRPC probes need no token: health stays open unless A2R_AUTH_PROTECT_HEALTH.
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              sleep:
                seconds: 5
          resources:
            requests:
              cpu: "2"
              memory: 1536Mi
            limits:
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          emptyDir:
            sizeLimit: 1Gi
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
