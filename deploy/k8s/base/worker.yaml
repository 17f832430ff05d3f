# Workers: stateless, as many as the jobs keep busy. On SIGTERM a worker stops leasing,
# finishes its current job for up to PUSHGEN_DRAIN_TIMEOUT_S (30 s) and then gives it back
# (ReleaseJob, no attempt used); terminationGracePeriodSeconds leaves it that time, so a
# scale-in, a rollout or a node drain loses no work.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-worker
  labels:
    app.kubernetes.io/name: pushgen-worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: pushgen-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pushgen-worker
    spec:
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Secret files are group-readable by this group (defaultMode 0440).
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: pushgen
          imagePullPolicy: IfNotPresent
          command: ["pushgen-worker"]
          envFrom:
            - configMapRef:
                name: pushgen-config
          env:
            - name: PUSHGEN_TOKEN_FILE
              value: /run/secrets/pushgen/token
            - name: PUSHGEN_DRAIN_TIMEOUT_S
              value: "30"
            # The pod's name, so the coordinator's /status tells workers apart.
            - name: PUSHGEN_WORKER_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            # Simulation threads = the CPU limit (rounded up), not the node's cores.
            - name: PUSHGEN_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            - name: AWS_ACCESS_KEY_ID
              valueFrom:
                secretKeyRef:
                  name: pushgen-s3
                  key: access-key-id
                  optional: true
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom:
                secretKeyRef:
                  name: pushgen-s3
                  key: secret-access-key
                  optional: true
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: token
              mountPath: /run/secrets/pushgen
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: token
          secret:
            secretName: pushgen-token
            defaultMode: 0440
        - name: tmp
          emptyDir: {}
---
# Scaling rule: workers are CPU-bound while jobs are ready and idle (leasing with a 2 s
# long poll) when none are, so CPU utilisation follows the ready queue. To scale on the queue
# itself, feed `sum(pushgen_jobs{state="ready"})` to an external-metrics adapter (KEDA or the
# Prometheus adapter) and target about one ready job per worker (deploy/k8s/README.md).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pushgen-worker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: pushgen-worker
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Scale in slowly: a worker between two jobs looks idle for a moment.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 25
          periodSeconds: 60
---
# At most a quarter of the workers drained at once (each gives its job back on SIGTERM).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: pushgen-worker
spec:
  maxUnavailable: 25%
  selector:
    matchLabels:
      app.kubernetes.io/name: pushgen-worker
