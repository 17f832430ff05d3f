apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-coordinator
spec:
  template:
    spec:
      containers:
        - name: coordinator
          env:
            - name: PUSHGEN_TLS_CERT
              value: /run/secrets/pushgen-tls/tls.crt
            - name: PUSHGEN_TLS_KEY
              value: /run/secrets/pushgen-tls/tls.key
            # For `kubectl exec deploy/pushgen-coordinator -- pushgen ...` (the CLI is in
            # this image).
            - name: PUSHGEN_TLS_CA
              value: /run/secrets/pushgen-ca/ca.crt
          readinessProbe:
            grpc: null
            httpGet:
              path: /metrics
              port: metrics
          livenessProbe:
            grpc: null
            httpGet:
              path: /metrics
              port: metrics
          volumeMounts:
            - name: tls
              mountPath: /run/secrets/pushgen-tls
              readOnly: true
            - name: ca
              mountPath: /run/secrets/pushgen-ca
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: pushgen-coordinator-tls
            defaultMode: 0440
        - name: ca
          secret:
            secretName: pushgen-ca
            defaultMode: 0440
