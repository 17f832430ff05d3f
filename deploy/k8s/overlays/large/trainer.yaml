# The trainer on a GPU node: the NVIDIA device plugin's resource, its node label and taint.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pushgen-trainer
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: trainer
          env:
            - name: PUSHGEN_DEVICE
              value: cuda
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "8"
              memory: 32Gi
              nvidia.com/gpu: 1
