"""pushgen's own rules for the rendered manifests (deploy/k8s/validate.sh): what the schemas
cannot know. Exits 1 naming every broken rule.

    check.py --known-env FILE [--compose FILE ...] RENDERED.yaml ...
"""
import argparse
import re
import sys

import yaml

# Made with `kubectl create secret` (deploy/k8s/README.md), never rendered: their keys.
DOCUMENTED_SECRETS = {
    "pushgen-token": {"token"},
    "pushgen-db": {"password"},
    "pushgen-s3": {"access-key-id", "secret-access-key"},
    "pushgen-coordinator-tls": {"tls.crt", "tls.key"},
    "pushgen-ca": {"ca.crt"},
}
KINDS = {("Deployment", "pushgen-coordinator"), ("Deployment", "pushgen-worker"),
         ("Deployment", "pushgen-trainer"), ("Service", "pushgen-coordinator"),
         ("HorizontalPodAutoscaler", "pushgen-worker"), ("PodDisruptionBudget", "pushgen-worker")}


def env_of(container):
    return {e["name"]: e for e in container.get("env", [])}


def check(path, known_env, problems):
    docs = [d for d in yaml.safe_load_all(open(path)) if d]
    name = path.rsplit("/", 1)[-1]
    have = {(d["kind"], d["metadata"]["name"]) for d in docs}
    for kind, obj in sorted(KINDS - have):
        problems.append(f"{name}: no {kind} {obj}")
    configmaps = {d["metadata"]["name"]: d.get("data", {}) for d in docs if d["kind"] == "ConfigMap"}
    for d in docs:
        if d["kind"] != "Deployment":
            continue
        obj = f"{name}: {d['metadata']['name']}"
        pod = d["spec"]["template"]["spec"]
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        for v in volumes.values():
            s = v.get("secret")
            if s and s["secretName"] not in DOCUMENTED_SECRETS:
                problems.append(f"{obj}: volume {v['name']} mounts the undocumented Secret {s['secretName']}")
        for c in pod["containers"]:
            env = env_of(c)
            names = set(env)
            for ref in c.get("envFrom", []):
                cm = ref.get("configMapRef", {}).get("name")
                if cm not in configmaps:
                    problems.append(f"{obj}: envFrom names the ConfigMap {cm}, which is not rendered")
                names |= set(configmaps.get(cm, {}))
            for n, e in env.items():
                ref = (e.get("valueFrom") or {}).get("secretKeyRef")
                if ref and ref["key"] not in DOCUMENTED_SECRETS.get(ref["name"], set()):
                    problems.append(f"{obj}: {n} reads key {ref['key']} of the undocumented Secret {ref['name']}")
            for n in sorted(x for x in names if x.startswith("PUSHGEN_") and x not in known_env):
                problems.append(f"{obj}: {n} is read by no pushgen binary (not in any --help)")
            for n, e in env.items():
                path_value = e.get("value") or ""
                if n.endswith(("_FILE", "_CERT", "_KEY", "_CA")) and path_value.startswith("/run/secrets/"):
                    mounted = any(path_value.startswith(m["mountPath"].rstrip("/") + "/") for m in c.get("volumeMounts", []))
                    if not mounted:
                        problems.append(f"{obj}: {n}={path_value} is under no volume mount")
            if d["metadata"]["name"] == "pushgen-coordinator":
                for p in ("readinessProbe", "livenessProbe"):
                    if p not in c:
                        problems.append(f"{obj}: no {p}")
                tls = "PUSHGEN_TLS_CERT" in env
                if tls and any("grpc" in c.get(p, {}) for p in ("readinessProbe", "livenessProbe")):
                    problems.append(f"{obj}: serves TLS but probes with the kubelet's plaintext gRPC probe")
                if not tls and any("grpc" not in c.get(p, {}) for p in ("readinessProbe", "livenessProbe")):
                    problems.append(f"{obj}: plaintext gRPC but a probe is not on the gRPC health service")
                ann = d["spec"]["template"]["metadata"].get("annotations", {})
                if ann.get("prometheus.io/scrape") != "true" or ann.get("prometheus.io/port") != "7071":
                    problems.append(f"{obj}: no Prometheus scrape annotations for the metrics port")
            else:
                drain = float((env.get("PUSHGEN_DRAIN_TIMEOUT_S") or {}).get("value", "30"))
                grace = pod.get("terminationGracePeriodSeconds", 30)
                if grace <= drain:
                    problems.append(f"{obj}: terminationGracePeriodSeconds {grace} is not longer than the "
                                    f"drain timeout {drain} s, so SIGKILL comes before ReleaseJob")
                if configmaps and "PUSHGEN_ENDPOINT" not in names:
                    problems.append(f"{obj}: no PUSHGEN_ENDPOINT")
                endpoint = next((cm.get("PUSHGEN_ENDPOINT", "") for cm in configmaps.values()), "")
                if endpoint.startswith("https://") and "PUSHGEN_TLS_CA" not in env:
                    problems.append(f"{obj}: https:// endpoint but no PUSHGEN_TLS_CA")
    return len(docs)


def check_compose(path, known_env, problems):
    text = open(path).read()
    for n in sorted(set(re.findall(r"^\s+(PUSHGEN_[A-Z0-9_]+):", text, re.M))):
        if n not in known_env:
            problems.append(f"{path}: {n} is read by no pushgen binary (not in any --help)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--known-env", required=True)
    ap.add_argument("--compose", action="append", default=[])
    ap.add_argument("rendered", nargs="+")
    a = ap.parse_args()
    known = set(open(a.known_env).read().split())
    if len(known) < 10:
        sys.exit(f"check.py: only {len(known)} variables in {a.known_env}: the binaries' --help was not read")
    # Variables compose.yaml sets for itself (interpolation, published ports), not the binaries.
    problems = []
    n = sum(check(p, known, problems) for p in a.rendered)
    for c in a.compose:
        check_compose(c, known, problems)
    if problems:
        print("check.py: " + "\n  ".join(["rules broken:"] + problems), file=sys.stderr)
        return 1
    print(f"check.py: {n} objects in {len(a.rendered)} renderings, {len(a.compose)} compose files: rules hold")
    return 0


if __name__ == "__main__":
    sys.exit(main())
