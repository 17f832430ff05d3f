# pushgen on Kubernetes, the base every overlay builds on (deploy/k8s/README.md):
# the coordinator (Deployment + Service), workers (Deployment + HorizontalPodAutoscaler +
# PodDisruptionBudget), one trainer, their settings in a ConfigMap. PostgreSQL and S3 are
# external services given by URL (config.env); the token, the database password and the S3
# keys are Secrets made with `kubectl create secret` (never in the repository).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: pushgen
    includeSelectors: false
resources:
  - coordinator.yaml
  - worker.yaml
  - trainer.yaml
configMapGenerator:
  - name: pushgen-config
    envs: [config.env]
images:
  - name: pushgen
    newTag: dev
  - name: pushgen-trainer
    newTag: dev
