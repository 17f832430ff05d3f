# The coordinator: one replica (it is the job store's only writer of leases; Recreate, so an
# update never runs two). gRPC 7070 for workers and the CLI, metrics 7071 for Prometheus.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-coordinator
  labels:
    app.kubernetes.io/name: pushgen-coordinator
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: pushgen-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pushgen-coordinator
      annotations:
        # /metrics needs no token and holds only counts (docs/SERVICE-CONTRACT.md).
        prometheus.io/scrape: "true"
        prometheus.io/port: "7071"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Secret files are group-readable by this group (defaultMode 0440).
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: pushgen
          imagePullPolicy: IfNotPresent
          command: ["pushgen-coordinator", "serve"]
          envFrom:
            - configMapRef:
                name: pushgen-config
          env:
            - name: PUSHGEN_LISTEN
              value: 0.0.0.0:7070
            - name: PUSHGEN_METRICS_LISTEN
              value: 0.0.0.0:7071
            - name: PUSHGEN_TOKEN_FILE
              value: /run/secrets/pushgen/token
            # Not in PUSHGEN_DB (the coordinator logs its store URL). An environment variable
            # rather than a PGPASSFILE: a Secret volume with an fsGroup is group-readable,
            # which libpq-style password files refuse.
            - name: PGPASSWORD
              valueFrom:
                secretKeyRef:
                  name: pushgen-db
                  key: password
          ports:
            - name: grpc
              containerPort: 7070
            - name: metrics
              containerPort: 7071
          # The gRPC health service answers without a token (kubelet's grpc probe speaks
          # plaintext only; components/tls switches these to the metrics port).
          readinessProbe:
            grpc:
              port: 7070
            periodSeconds: 5
            failureThreshold: 3
          livenessProbe:
            grpc:
              port: 7070
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: token
              mountPath: /run/secrets/pushgen
              readOnly: true
      volumes:
        - name: token
          secret:
            secretName: pushgen-token
            defaultMode: 0440
---
apiVersion: v1
kind: Service
metadata:
  name: pushgen-coordinator
  labels:
    app.kubernetes.io/name: pushgen-coordinator
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "7071"
    prometheus.io/path: /metrics
spec:
  selector:
    app.kubernetes.io/name: pushgen-coordinator
  ports:
    - name: grpc
      port: 7070
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 7071
      targetPort: metrics
