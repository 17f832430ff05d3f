#!/usr/bin/env python3
"""Checks deploy/grafana/dashboards/pushgen.json, so the dashboard cannot silently rot:

- it is the JSON model Grafana's file provisioning loads (uid, title, schemaVersion, panels
  with unique ids, a known type, a grid position inside the 24-column grid, and targets that
  each have a refId and a PromQL expr), every panel and target on the datasource uid that
  provisioning/datasources/prometheus.yaml provisions;
- every metric a query names is one the coordinator registers in coordinator/src/metrics.rs
  (a counter as NAME_total, a histogram as NAME_bucket/_sum/_count, a gauge as NAME);
- with --metrics FILE (a scrape of a live coordinator's /metrics), every such metric is in the
  scrape too, except those named by --allow-absent (a counter family shows up only once it
  has counted something).

    check-dashboard.py DASHBOARD [--metrics FILE] [--allow-absent a,b] [--list-exprs]

--list-exprs prints every query, one a line (deploy/multihost/run.sh hands them to a live
Prometheus, which must accept each). Prints one line saying what was checked; exits 1 naming
every problem.
"""
import argparse
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PANEL_TYPES = {"timeseries", "stat", "gauge", "bargauge", "table", "text", "heatmap", "piechart"}


def registered_metrics(source):
    """Sample names the coordinator exports, from its registrations and field types."""
    text = open(source).read()
    struct = re.search(r"pub struct Metrics \{(.*?)\n\}", text, re.S)
    if not struct:
        raise SystemExit(f"check-dashboard.py: no `pub struct Metrics` in {source}")
    fields = dict(re.findall(r"^\s+(\w+):\s*(.+),\s*$", struct.group(1), re.M))
    names = set()
    for name, field in re.findall(r'register\(\s*"(\w+)",\s*"[^"]*",\s*m\.(\w+)\.clone\(\)', text, re.S):
        ty = fields.get(field, "")
        base = f"pushgen_{name}"
        if "Histogram" in ty:
            names |= {base + "_bucket", base + "_sum", base + "_count"}
        elif "Counter" in ty:
            names.add(base + "_total")
        elif "Gauge" in ty:
            names.add(base)
        else:
            raise SystemExit(f"check-dashboard.py: cannot tell the type of {name} ({field}: {ty!r})")
    if not names:
        raise SystemExit(f"check-dashboard.py: no metric registrations found in {source}")
    return names


def provisioned_uid(path):
    m = re.search(r"^\s*uid:\s*(\S+)\s*$", open(path).read(), re.M)
    if not m:
        raise SystemExit(f"check-dashboard.py: no datasource uid in {path}")
    return m.group(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dashboard")
    ap.add_argument("--metrics")
    ap.add_argument("--allow-absent", default="")
    ap.add_argument("--list-exprs", action="store_true")
    ap.add_argument("--source", default=os.path.join(ROOT, "coordinator/src/metrics.rs"))
    ap.add_argument("--datasource", default=os.path.join(HERE, "provisioning/datasources/prometheus.yaml"))
    a = ap.parse_args()

    d = json.load(open(a.dashboard))
    problems = []
    for key, ty in (("uid", str), ("title", str), ("schemaVersion", int), ("panels", list)):
        if not isinstance(d.get(key), ty):
            problems.append(f"dashboard: `{key}` missing or not a {ty.__name__}")
    uid = provisioned_uid(a.datasource)
    exprs, ids = [], set()
    for p in d.get("panels", []):
        where = f"panel {p.get('id')} ({p.get('title')!r})"
        if not isinstance(p.get("id"), int) or p["id"] in ids:
            problems.append(f"{where}: id missing, not an integer or not unique")
        ids.add(p.get("id"))
        if p.get("type") not in PANEL_TYPES:
            problems.append(f"{where}: unknown type {p.get('type')!r}")
        if not p.get("title"):
            problems.append(f"{where}: no title")
        g = p.get("gridPos", {})
        if not all(isinstance(g.get(k), int) for k in "xywh") or g["x"] + g["w"] > 24 or g["w"] < 1 or g["h"] < 1:
            problems.append(f"{where}: gridPos {g} is not inside the 24-column grid")
        if (p.get("datasource") or {}).get("uid") != uid:
            problems.append(f"{where}: datasource is not the provisioned uid {uid!r}")
        targets = p.get("targets") or []
        if not targets:
            problems.append(f"{where}: no targets")
        for t in targets:
            if not t.get("refId") or not isinstance(t.get("expr"), str) or not t["expr"].strip():
                problems.append(f"{where}: a target without refId or expr")
                continue
            if (t.get("datasource") or {}).get("uid") != uid:
                problems.append(f"{where}: target {t['refId']} is not on the provisioned datasource")
            exprs.append(t["expr"])
    if a.list_exprs:
        print("\n".join(exprs))
        return 0

    exported = registered_metrics(a.source)
    named = set()
    for e in exprs:
        named |= set(re.findall(r"\bpushgen_[a-z_]+\b", e))
    for n in sorted(named - exported):
        problems.append(f"metric {n} is not exported by the coordinator ({a.source})")
    live_note = ""
    if a.metrics:
        live = set(re.findall(r"^(pushgen_[a-z_]+)[{ ]", open(a.metrics).read(), re.M))
        absent_ok = {n for n in a.allow_absent.split(",") if n}
        for n in sorted((named & exported) - live - absent_ok):
            problems.append(f"metric {n} is not in the live scrape {a.metrics}")
        live_note = f", {len(named & live)} of them in the live scrape"
    if problems:
        print("check-dashboard.py: " + "; ".join(problems), file=sys.stderr)
        return 1
    print(f"{len(d['panels'])} panels, {len(exprs)} queries, {len(named)} metrics, all exported{live_note}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
