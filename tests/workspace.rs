//! The workspace's structural invariants, checked over `cargo metadata` and the sources:
//!
//! - dependencies point down: `pushgen-core` depends on no other pushgen crate and links no
//!   physics, no async runtime, no network and no storage;
//! - no physics in the contract or the coordinator: `pushgen-proto` and `pushgen-coordinator`
//!   have neither rapier3d nor `pushgen-sim` among their dependencies (the agent does, through
//!   `pushgen-artifacts`' shard format: every runner simulates or reads shards anyway);
//! - no libtorch outside the trainer: only `pushgen-trainer` has `tch` / `torch-sys`;
//! - the simulator knows no network and no files: no async, gRPC, SQL or object-store crate in
//!   its dependencies, and no `std::fs`, `std::net` or `File` in its library source;
//! - no unused dependency: every dependency a crate declares is named in its sources (the
//!   check `cargo machete` makes, without installing it), except the few listed with why.
//!
//! Only normal and build dependencies count for what a crate links; dev-dependencies are
//! checked for use only.

use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Declared dependencies that no source names, each with the reason it is still needed.
const USED_WITHOUT_BEING_NAMED: &[(&str, &str, &str)] = &[
    (
        "pushgen-trainer",
        "torch-sys",
        "gives build.rs the libtorch directory (DEP_TCH_LIBTORCH_LIB) for the rpath",
    ),
    (
        "pushgen-proto",
        "prost",
        "the code generated from pushgen.proto (in OUT_DIR) uses it",
    ),
    (
        "pushgen-proto",
        "tonic-prost",
        "the code generated from pushgen.proto (in OUT_DIR) uses it",
    ),
];

struct Workspace {
    /// Package name -> (manifest directory, declared dependencies).
    members: BTreeMap<String, (PathBuf, Vec<Dependency>)>,
    /// Package id -> names of the packages its normal and build dependencies resolve to.
    graph: BTreeMap<String, Vec<String>>,
    /// Package name of each package id.
    names: BTreeMap<String, String>,
    /// Package ids of the workspace members by name.
    member_ids: BTreeMap<String, String>,
}

struct Dependency {
    /// The crate name as the source spells it (`-` as `_`, or the rename).
    crate_name: String,
    /// The package name.
    package: String,
    /// `normal`, `build` or `dev`.
    kind: String,
}

fn workspace() -> Workspace {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--locked"])
        .current_dir(&root)
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata is JSON");
    let member_set: BTreeSet<&str> = meta["workspace_members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let mut ws = Workspace {
        members: BTreeMap::new(),
        graph: BTreeMap::new(),
        names: BTreeMap::new(),
        member_ids: BTreeMap::new(),
    };
    for p in meta["packages"].as_array().unwrap() {
        let id = p["id"].as_str().unwrap().to_string();
        let name = p["name"].as_str().unwrap().to_string();
        ws.names.insert(id.clone(), name.clone());
        if !member_set.contains(id.as_str()) {
            continue;
        }
        let dir = Path::new(p["manifest_path"].as_str().unwrap())
            .parent()
            .unwrap()
            .to_path_buf();
        let deps = p["dependencies"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| {
                let package = d["name"].as_str().unwrap().to_string();
                let crate_name = d["rename"].as_str().unwrap_or(&package).replace('-', "_");
                let kind = d["kind"].as_str().unwrap_or("normal").to_string();
                Dependency {
                    crate_name,
                    package,
                    kind,
                }
            })
            .collect();
        ws.member_ids.insert(name.clone(), id);
        ws.members.insert(name, (dir, deps));
    }
    for node in meta["resolve"]["nodes"].as_array().unwrap() {
        let id = node["id"].as_str().unwrap().to_string();
        let linked = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].as_str() != Some("dev"))
            })
            .map(|d| d["pkg"].as_str().unwrap().to_string())
            .collect();
        ws.graph.insert(id, linked);
    }
    ws
}

impl Workspace {
    /// Every package `member` links (normal and build dependencies, transitively).
    fn closure(&self, member: &str) -> BTreeSet<String> {
        let start = self
            .member_ids
            .get(member)
            .unwrap_or_else(|| panic!("{member} is not a workspace member"));
        let mut seen = BTreeSet::new();
        let mut stack = vec![start.clone()];
        while let Some(id) = stack.pop() {
            for dep in self.graph.get(&id).into_iter().flatten() {
                if seen.insert(dep.clone()) {
                    stack.push(dep.clone());
                }
            }
        }
        seen.into_iter().map(|id| self.names[&id].clone()).collect()
    }

    /// The members of `closure(member)` among `forbidden`.
    fn links_any(&self, member: &str, forbidden: &[&str]) -> Vec<String> {
        let closure = self.closure(member);
        forbidden
            .iter()
            .filter(|f| closure.contains(**f))
            .map(|f| f.to_string())
            .collect()
    }
}

const PHYSICS: &[&str] = &["rapier3d", "parry3d", "pushgen-sim"];
const LIBTORCH: &[&str] = &["tch", "torch-sys"];
const NETWORK_AND_STORAGE: &[&str] = &[
    "tokio",
    "tonic",
    "hyper",
    "sqlx",
    "object_store",
    "reqwest",
    "axum",
];

#[test]
fn core_depends_on_no_other_pushgen_crate_and_no_physics_runtime_or_storage() {
    let ws = workspace();
    let closure = ws.closure("pushgen-core");
    let pushgen: Vec<_> = closure
        .iter()
        .filter(|n| n.starts_with("pushgen-"))
        .collect();
    assert!(pushgen.is_empty(), "pushgen-core depends on {pushgen:?}");
    let bad = ws.links_any(
        "pushgen-core",
        &[PHYSICS, LIBTORCH, NETWORK_AND_STORAGE].concat(),
    );
    assert!(bad.is_empty(), "pushgen-core links {bad:?}");
}

#[test]
fn contract_and_coordinator_link_no_physics_and_no_libtorch() {
    let ws = workspace();
    for member in ["pushgen-proto", "pushgen-coordinator"] {
        let bad = ws.links_any(member, &[PHYSICS, LIBTORCH].concat());
        assert!(bad.is_empty(), "{member} links {bad:?}");
    }
}

#[test]
fn only_the_trainer_links_libtorch() {
    let ws = workspace();
    let linking: Vec<_> = ws
        .members
        .keys()
        .filter(|m| !ws.links_any(m, LIBTORCH).is_empty())
        .cloned()
        .collect();
    assert_eq!(linking, vec!["pushgen-trainer".to_string()]);
}

#[test]
fn simulator_knows_no_network_and_no_files() {
    let ws = workspace();
    let bad = ws.links_any(
        "pushgen-sim",
        &[
            LIBTORCH,
            NETWORK_AND_STORAGE,
            &["pushgen-proto", "pushgen-artifacts"],
        ]
        .concat(),
    );
    assert!(bad.is_empty(), "pushgen-sim links {bad:?}");
    let (dir, _) = &ws.members["pushgen-sim"];
    let mut offenders = Vec::new();
    for file in rust_files(&dir.join("src")) {
        let text = std::fs::read_to_string(&file).unwrap();
        for needle in [
            "std::fs",
            "std::net",
            "File::",
            "TcpStream",
            "std::env::var",
        ] {
            if text.contains(needle) {
                offenders.push(format!("{} uses {needle}", file.display()));
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
}

#[test]
fn every_declared_dependency_is_used() {
    let ws = workspace();
    let mut unused = Vec::new();
    for (member, (dir, deps)) in &ws.members {
        let library_sources = sources_of(dir, &["src", "build.rs"]);
        let all_sources = sources_of(dir, &["src", "build.rs", "tests", "benches", "examples"])
            + &top_level_test_sources(dir);
        for d in deps {
            let haystack = if d.kind == "dev" {
                &all_sources
            } else {
                &library_sources
            };
            let excused = USED_WITHOUT_BEING_NAMED
                .iter()
                .any(|(m, p, _)| m == member && *p == d.package);
            if !excused && !names_crate(haystack, &d.crate_name) {
                unused.push(format!("{member}: {} ({})", d.package, d.kind));
            }
        }
    }
    assert!(
        unused.is_empty(),
        "dependencies declared but never named in the crate's sources (remove them, or add \
         them to USED_WITHOUT_BEING_NAMED with the reason): {unused:#?}"
    );
}

/// Whether `source` names crate `name` as a path root: `name::...` (paths, attribute macros
/// such as `#[tokio::test]`), `use name;` or `use name as ...`, `extern crate name`.
fn names_crate(source: &str, name: &str) -> bool {
    let mut from = 0;
    while let Some(at) = source[from..].find(name) {
        let start = from + at;
        let end = start + name.len();
        from = end;
        let before = &source[..start];
        // `x_name` or `a::name` is not the crate `name` at the root of a path.
        if before
            .bytes()
            .last()
            .is_some_and(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b':')
        {
            continue;
        }
        let after = &source[end..];
        if after.starts_with("::") {
            return true;
        }
        let imported = before.ends_with("use ") || before.ends_with("extern crate ");
        if imported && (after.starts_with(';') || after.starts_with(" as ")) {
            return true;
        }
    }
    false
}

fn sources_of(dir: &Path, parts: &[&str]) -> String {
    let mut all = String::new();
    for part in parts {
        let p = dir.join(part);
        let files = if p.is_file() { vec![p] } else { rust_files(&p) };
        for f in files {
            all.push_str(&std::fs::read_to_string(&f).unwrap());
            all.push('\n');
        }
    }
    all
}

/// The `tests/` crate keeps its test files at its root (`service.rs`, this file).
fn top_level_test_sources(dir: &Path) -> String {
    let mut all = String::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "rs") {
            all.push_str(&std::fs::read_to_string(&p).unwrap());
        }
    }
    all
}

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for entry in entries {
        let p = entry.unwrap().path();
        if p.is_dir() {
            out.extend(rust_files(&p));
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
    out.sort();
    out
}

#[test]
fn the_unused_dependency_check_can_fail() {
    // The detector itself: a crate at the root of a path counts; a name that is only part of
    // another identifier, or a module of the same name inside another path, does not.
    assert!(names_crate("use serde::Deserialize;", "serde"));
    assert!(names_crate("#[tokio::test]\nasync fn t() {}", "tokio"));
    assert!(names_crate("let x = anyhow::anyhow!(\"x\");", "anyhow"));
    assert!(!names_crate("use serde_json::Value;", "serde"));
    assert!(!names_crate("let my_tokio_thing = 1;", "tokio"));
    assert!(!names_crate("fn rand_seed() {}", "rand"));
    assert!(!names_crate("use crate::tokio::x;", "tokio"));
    assert!(names_crate("extern crate hex;", "hex"));
}
