# Workers and the trainer (one container each): trust the cluster's CA for
# https://pushgen-coordinator:7070. A JSON patch, so one patch serves both Deployments.
- op: add
  path: /spec/template/spec/containers/0/env/-
  value:
    name: PUSHGEN_TLS_CA
    value: /run/secrets/pushgen-ca/ca.crt
- op: add
  path: /spec/template/spec/containers/0/volumeMounts/-
  value:
    name: ca
    mountPath: /run/secrets/pushgen-ca
    readOnly: true
- op: add
  path: /spec/template/spec/volumes/-
  value:
    name: ca
    secret:
      secretName: pushgen-ca
      defaultMode: 0440
