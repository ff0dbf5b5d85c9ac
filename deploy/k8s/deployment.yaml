# Stateless replicas: each has its own pool and cache; scale with the HPA.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: raceline
  labels:
    app.kubernetes.io/name: raceline
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: raceline
  template:
    metadata:
      labels:
        app.kubernetes.io/name: raceline
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # The drain ends by RACELINE_DRAIN_TIMEOUT_S (25 s) whatever clients do, and a job
      # started just before SIGTERM ends by RACELINE_JOB_TIMEOUT_MS (20 s): both inside this.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: raceline
          image: raceline:latest
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: raceline
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          resources:
            # 2 CPUs for RACELINE_WORKERS=2: the pool, not the node, bounds the work.
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
