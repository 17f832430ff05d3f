apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-worker
spec:
  replicas: 16
  template:
    spec:
      # Spread the workers over the nodes so that one node's loss is a small share of them.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: pushgen-worker
      containers:
        - name: worker
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
