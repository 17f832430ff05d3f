# The trainer (the image with libtorch): trains and runs the learned policy's evaluations.
# Graceful termination as the worker's: on SIGTERM it finishes or, after 30 s, releases its
# job, which resumes from its last published checkpoint on the next trainer.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-trainer
  labels:
    app.kubernetes.io/name: pushgen-trainer
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pushgen-trainer
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pushgen-trainer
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
        - name: trainer
          image: pushgen-trainer
          imagePullPolicy: IfNotPresent
          command: ["pushgen-trainer", "serve"]
          envFrom:
            - configMapRef:
                name: pushgen-config
          env:
            - name: PUSHGEN_TOKEN_FILE
              value: /run/secrets/pushgen/token
            - name: PUSHGEN_DRAIN_TIMEOUT_S
              value: "30"
            - name: PUSHGEN_TRAINER_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: PUSHGEN_DEVICE
              value: auto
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
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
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
