apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-coordinator
spec:
  template:
    spec:
      containers:
        - name: coordinator
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 8Gi
