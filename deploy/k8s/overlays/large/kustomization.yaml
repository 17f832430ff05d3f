# A large cluster: TLS between the pods (components/tls), 8 to 200 workers of 2 to 4 cores,
# a coordinator sized for them, and the trainer on a GPU node (the CUDA image:
# deploy/build-images.sh --torch-variant cuda --tag cuda). One coordinator on PostgreSQL
# carries about 1,000 workers' leases (BENCHMARKS.md, "Load"); past that, split the work
# into campaigns on separate coordinators.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: pushgen
resources:
  - ../../base
  - namespace.yaml
components:
  - ../../components/tls
images:
  - name: pushgen-trainer
    newTag: cuda
patches:
  - path: coordinator.yaml
  - path: worker.yaml
  - path: trainer.yaml
  - target:
      kind: HorizontalPodAutoscaler
      name: pushgen-worker
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 8
      - op: replace
        path: /spec/maxReplicas
        value: 200
