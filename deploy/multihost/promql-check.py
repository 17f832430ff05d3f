"""Runs in the Prometheus container of the multi-host test (deploy/multihost/run.sh): every
PromQL query read from stdin (one a line: the dashboard's) must be accepted by Prometheus,
and Prometheus must have scraped the coordinator. Prints one JSON object."""
import json
import sys
import urllib.error
import urllib.parse
import urllib.request


def query(q):
    u = "http://localhost:9090/api/v1/query?" + urllib.parse.urlencode({"query": q})
    try:
        return json.load(urllib.request.urlopen(u, timeout=10))
    except urllib.error.HTTPError as e:
        return json.load(e)


rejected, n = [], 0
for line in sys.stdin:
    q = line.strip()
    if q:
        n += 1
        r = query(q)
        if r.get("status") != "success":
            rejected.append(q + ": " + str(r.get("error")))
up = query('up{job="pushgen-coordinator"}')["data"]["result"]
jobs = query("sum(pushgen_jobs)")["data"]["result"]
print(json.dumps({
    "exprs": n,
    "rejected": rejected,
    "coordinator_scraped": bool(up) and up[0]["value"][1] == "1" and bool(jobs),
}))
