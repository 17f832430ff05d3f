# A small cluster (a few nodes, or one: kind, k3s, minikube) on a trusted network: 2 to 4
# workers, gRPC in plaintext with the kubelet's gRPC health probes. For TLS between the nodes
# add `components: [../../components/tls]` (the large overlay does).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: pushgen
resources:
  - ../../base
  - namespace.yaml
patches:
  - target:
      kind: HorizontalPodAutoscaler
      name: pushgen-worker
    patch: |-
      - op: replace
        path: /spec/maxReplicas
        value: 4
  - target:
      kind: Deployment
      name: pushgen-worker
    patch: |-
      - op: replace
        path: /spec/replicas
        value: 2
