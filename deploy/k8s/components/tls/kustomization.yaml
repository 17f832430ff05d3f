# TLS for gRPC between the pods (deploy/k8s/README.md, "TLS"): the coordinator serves the
# certificate of the Secret pushgen-coordinator-tls (type kubernetes.io/tls); workers and the
# trainer trust the CA of the Secret pushgen-ca (key ca.crt) and connect to https://.
# The kubelet's grpc probe speaks plaintext only, so the coordinator's probes move to its
# metrics port, which answers once both listeners are bound and the job store is open.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: coordinator-tls.yaml
  - path: agent-tls.yaml
    target:
      kind: Deployment
      name: "pushgen-(worker|trainer)"
configMapGenerator:
  - name: pushgen-config
    behavior: merge
    literals:
      - PUSHGEN_ENDPOINT=https://pushgen-coordinator:7070
