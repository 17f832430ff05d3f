//! Whole-system tests with real processes on loopback: `pushgen up` with two workers running
//! the smoke campaign end to end, reruns giving byte-identical shards, a worker killed with
//! SIGKILL in the middle of a rollouts job losing and duplicating nothing, the smoke campaign
//! with a trainer, and a trainer killed after its first checkpoint resuming from it.

use pushgen_artifacts::{
    ArtifactKind, ArtifactStore, Manifest, ShardReader, sha256_hex, verify_manifest,
};
use pushgen_e2e::cluster::{list_jobs, manifest_digests};
use pushgen_e2e::{Proc, Up, assert_all_end, bin, http_get, json_of, pushgen, wait_for};
use pushgen_proto::{CampaignSpec, v1};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Duration;

const CAMPAIGN_TIMEOUT: Duration = Duration::from_secs(300);

/// `pushgen up` flags for two one-thread workers and no trainer.
const TWO_WORKERS: &[&str] = &["--workers", "2", "--trainers", "0", "--worker-threads", "1"];

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// The campaign's manifest, verified against the store (sizes and checksums).
fn verified_manifest(artifacts: &Path, id: &str) -> Manifest {
    let rt = runtime();
    let store = ArtifactStore::open(artifacts.to_str().unwrap()).unwrap();
    rt.block_on(async {
        let m = Manifest::read_campaign(&store, id).await.unwrap();
        verify_manifest(&store, &m).await.unwrap();
        m
    })
}

/// Shard key (relative to the campaign) -> sha256.
fn shard_digests(m: &Manifest) -> BTreeMap<String, String> {
    let prefix = format!("campaigns/{}/", m.campaign_id);
    m.of_kind(ArtifactKind::Shard)
        .map(|e| {
            (
                e.key.strip_prefix(&prefix).unwrap().to_string(),
                e.sha256.clone(),
            )
        })
        .collect()
}

/// `pushgen submit` with `spec_args` (`--preset smoke`, `--spec FILE`, ...) and connection
/// flags `conn` (`--data DIR` or `--endpoint URL --token T`); the campaign id.
fn submit(conn: &[&str], spec_args: &[&str]) -> String {
    let mut args = vec!["submit"];
    args.extend_from_slice(conn);
    args.extend_from_slice(spec_args);
    let out = pushgen(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

/// `pushgen watch ID --json` with connection flags `conn`: the final status.
fn watch_json(conn: &[&str], id: &str) -> serde_json::Value {
    let mut args = vec!["watch", id, "--json"];
    args.extend_from_slice(conn);
    json_of(&pushgen(&args))
}

/// [`submit`], then [`watch_json`] until it ends, which must be in success.
fn submit_and_watch(conn: &[&str], spec_args: &[&str]) -> String {
    let id = submit(conn, spec_args);
    let watched = watch_json(conn, &id);
    assert_eq!(watched["state"], "succeeded", "{watched:#}");
    id
}

#[test]
fn smoke_campaign_end_to_end_with_two_workers() {
    let dir = tempfile::tempdir().unwrap();
    let mut up = Up::start(dir.path(), TWO_WORKERS, 3);
    let data = up.data.clone();
    let data_s = data.to_str().unwrap().to_string();
    let endpoint: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("endpoint.json")).unwrap())
            .unwrap();
    let d = ["--data", data_s.as_str()];
    let id = submit_and_watch(&d, &["--preset", "smoke", "--no-train"]);

    // Every job done, counts as the spec says.
    let spec = CampaignSpec::smoke().with_no_train();
    let status = json_of(&pushgen(&["status", &id, "--json", "--data", &data_s]));
    assert_eq!(status["id"], id.as_str());
    assert_eq!(status["state"], "succeeded");
    let total = spec.job_count() as u64;
    assert_eq!(status["jobs"]["total"], total, "{status:#}");
    assert_eq!(status["jobs"]["succeeded"], total, "{status:#}");
    // Where the time went: every stage's span, in DAG order, and the shares of the runners'
    // busy time adding up to the whole.
    let stages = status["stages"].as_object().unwrap();
    let at = |stage: &str, field: &str| stages[stage][field].as_i64().unwrap();
    for (name, s) in stages {
        assert!(
            at(name, "started_at_ms") <= at(name, "finished_at_ms"),
            "{name}: {s:#}"
        );
        assert!(s["job_seconds"].as_f64().unwrap() >= 0.0, "{name}: {s:#}");
    }
    assert!(at("transitions", "finished_at_ms") <= at("solve", "finished_at_ms"));
    assert!(at("solve", "finished_at_ms") <= at("rollouts", "finished_at_ms"));
    assert!(at("rollouts", "finished_at_ms") <= at("report", "started_at_ms"));
    let shares: f64 = stages
        .values()
        .map(|s| s["job_time_share"].as_f64().unwrap())
        .sum();
    assert!((shares - 1.0).abs() < 1e-9, "{status:#}");
    // CPU time measured by the runners: sampling transitions is real work, and the shares
    // of the campaign's CPU time add up to the whole.
    assert!(
        stages["transitions"]["cpu_seconds"].as_f64().unwrap() > 0.0,
        "{status:#}"
    );
    let cpu_shares: f64 = stages
        .values()
        .map(|s| s["cpu_share"].as_f64().unwrap())
        .sum();
    assert!((cpu_shares - 1.0).abs() < 1e-9, "{status:#}");

    // The manifest lists what the spec implies, and every checksum verifies.
    let artifacts = data.join("artifacts");
    let m = verified_manifest(&artifacts, &id);
    let t = spec.training_sizes.len();
    assert_eq!(
        m.of_kind(ArtifactKind::Transitions).count(),
        t * spec.mdp.state_ranges().len()
    );
    assert_eq!(m.of_kind(ArtifactKind::Expert).count(), t);
    assert_eq!(
        m.of_kind(ArtifactKind::Shard).count(),
        t * spec.rollouts.sequence_ranges().len()
    );
    assert_eq!(
        m.of_kind(ArtifactKind::Eval).count(),
        spec.evaluations().len()
    );
    let counts = m.dataset_counts();
    assert_eq!(
        counts.sequences,
        t as u64 * u64::from(spec.rollouts.sequences_per_size)
    );
    assert!(counts.pairs >= counts.sequences, "{counts:?}");

    // Metrics show the jobs.
    let metrics_addr = endpoint["metrics"]
        .as_str()
        .unwrap()
        .trim_start_matches("http://")
        .to_string();
    let metrics = http_get(&metrics_addr, "/metrics").unwrap();
    for kind in ["transitions", "solve", "rollouts", "evaluate", "report"] {
        assert!(metrics.contains(kind), "/metrics lacks {kind}:\n{metrics}");
    }
    // `/status` shows campaigns and workers by name: without the token it is refused.
    let refused = http_get(&metrics_addr, "/status").unwrap_err().to_string();
    assert!(refused.contains(" 401 "), "{refused}");

    // The report: Table I as Markdown and JSON.
    let md = pushgen(&["report", &id, "--data", &data_s]);
    let md = String::from_utf8(md.stdout).unwrap();
    assert!(md.contains("6x14") || md.contains("(6, 14)"), "{md}");
    let report = json_of(&pushgen(&["report", &id, "--json", "--data", &data_s]));
    let rows = report["rows"].as_array().unwrap();
    assert!(rows.iter().any(|r| r["policy"] == "baseline"));
    assert!(rows.iter().any(|r| r["policy"] == "expert"));
    assert_eq!(report["dataset"]["pairs"], counts.pairs);
    // Without a learned policy the strips show the expert, on up to two training sizes.
    assert_eq!(
        report_strips(&artifacts, &m, "expert"),
        spec.training_sizes.len().min(2)
    );

    // The same spec again: byte-identical shards.
    let again = submit_and_watch(&d, &["--preset", "smoke", "--no-train"]);
    assert_ne!(again, id);
    let m2 = verified_manifest(&artifacts, &again);
    assert_eq!(shard_digests(&m2), shard_digests(&m));

    // A wrong token is refused with a clear message.
    let bad = pushgen(&["status", &id, "--data", &data_s, "--token", "wrong"]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("Unauthenticated"), "{err}");

    stop_with_sigterm(&mut up);
}

/// SIGTERM to `pushgen up`: it exits in success within 60 s, removes `endpoint.json`, and
/// every child it had has ended.
fn stop_with_sigterm(up: &mut Up) {
    let children = up.children();
    up.proc.signal(nix::sys::signal::Signal::SIGTERM);
    let exit = up.proc.wait_timeout(Duration::from_secs(60));
    assert!(exit.is_some(), "pushgen up did not stop on SIGTERM");
    assert!(!up.data.join("endpoint.json").exists());
    assert!(exit.unwrap().success(), "{}", up.log_text());
    assert_all_end(&children, Duration::from_secs(10));
}

/// Starts `pushgen-coordinator serve` on loopback with short leases (2 s TTL, heartbeats every
/// 0.3 s, 0.2 s retry backoff), its SQLite file and artifacts under `data`, and returns it with
/// its gRPC endpoint once it listens.
fn start_coordinator(data: &Path, token: &str) -> (Proc, String) {
    std::fs::write(data.join("token"), token).unwrap();
    let artifacts = data.join("artifacts");
    let db = format!("sqlite://{}", data.join("jobs.db").display());
    let ready = data.join("ready.json");
    let coordinator = Proc::start(
        "coordinator",
        &bin("pushgen-coordinator"),
        &[
            "serve",
            "--db",
            &db,
            "--artifacts",
            artifacts.to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "127.0.0.1:0",
            "--token-file",
            data.join("token").to_str().unwrap(),
            "--ready-file",
            ready.to_str().unwrap(),
            "--lease-ttl-s",
            "2",
            "--heartbeat-s",
            "0.3",
            "--backoff-s",
            "0.2",
        ],
        &data.join("coordinator.log"),
    );
    let grpc: String = wait_for("the coordinator", Duration::from_secs(60), || {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&ready).ok()?).ok()?;
        Some(format!("http://{}", v["grpc"].as_str()?))
    });
    (coordinator, grpc)
}

/// The metrics address of the coordinator [`start_coordinator`] started under `data`.
fn metrics_address(data: &Path) -> String {
    let ready: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("ready.json")).unwrap()).unwrap();
    ready["metrics"].as_str().unwrap().to_string()
}

/// Starts `binary args... --endpoint grpc --token token --name name`, logging at info level
/// (whatever RUST_LOG the tests run with) to `data/{name}.log`.
fn connected(
    data: &Path,
    binary: &str,
    args: &[&str],
    grpc: &str,
    token: &str,
    name: &str,
) -> Proc {
    let mut all = args.to_vec();
    all.extend_from_slice(&["--endpoint", grpc, "--token", token, "--name", name]);
    let log = data.join(format!("{name}.log"));
    Proc::start_with_env(name, &bin(binary), &all, &[("RUST_LOG", "info")], &log)
}

/// The keys of the artifacts the coordinator has registered for campaign `id`.
fn registered_keys(grpc: &str, token: &str, id: &str) -> Vec<String> {
    runtime().block_on(async {
        let mut c = pushgen_proto::connect_campaigns(grpc, token, None)
            .await
            .unwrap();
        c.list_artifacts(v1::ListArtifactsRequest {
            campaign_id: id.to_string(),
        })
        .await
        .unwrap()
        .into_inner()
        .artifacts
        .into_iter()
        .filter_map(|a| a.artifact.map(|r| r.key))
        .collect()
    })
}

/// A spec whose rollouts jobs run long enough (about a second each here) to be killed in
/// the middle.
const KILL_SPEC: &str = r#"
name = "kill-test"
seed = 7
training_sizes = ["6x14"]
novel_sizes = []

[mdp]
resolution_m = 0.02
bound_m = 0.24
ori_bins = 12
samples_per_state_action = 2
states_per_job = 3456

[rollouts]
sequences_per_size = 48
sequences_per_job = 24
max_steps = 30

[eval]
trials_per_size = 2
push_budget = 30
"#;

#[test]
fn killed_worker_mid_rollouts_loses_and_duplicates_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path();
    let token = "e2e-token-kill-test";
    let spec_path = data.join("spec.toml");
    std::fs::write(&spec_path, KILL_SPEC).unwrap();
    let spec_path = spec_path.to_str().unwrap();
    let spec = CampaignSpec::from_toml(KILL_SPEC).unwrap();
    let artifacts = data.join("artifacts");
    let (_coordinator, grpc) = start_coordinator(data, token);
    let conn = ["--endpoint", grpc.as_str(), "--token", token];
    let worker = |name: &str| {
        connected(
            data,
            "pushgen-worker",
            &["--threads", "1"],
            &grpc,
            token,
            name,
        )
    };
    let victim = worker("victim");
    let id = submit(&conn, &["--spec", spec_path]);

    // Kill the only worker as soon as it holds a rollouts lease.
    wait_for("a leased rollouts job", CAMPAIGN_TIMEOUT, || {
        let mut args = vec!["status", id.as_str(), "--json"];
        args.extend_from_slice(&conn);
        let s = json_of(&pushgen(&args));
        (s["stages"]["rollouts"]["jobs"]["leased"].as_u64() >= Some(1)).then_some(())
    });
    victim.signal(nix::sys::signal::Signal::SIGKILL);
    drop(victim);
    let _survivor = worker("survivor");
    assert_eq!(watch_json(&conn, &id)["state"], "succeeded");

    // The killed job was leased again after its lease expired.
    let jobs = list_jobs(&grpc, token, &id);
    assert!(
        jobs.iter()
            .any(|j| j.kind == v1::JobKind::Rollouts as i32 && j.attempt >= 2),
        "no rollouts job was re-leased: {jobs:#?}"
    );

    // Exactly the expected samples: every (sequence, step) once, every sequence present.
    let rt = runtime();
    let m = verified_manifest(&artifacts, &id);
    let store = ArtifactStore::open(artifacts.to_str().unwrap()).unwrap();
    let mut seen = BTreeSet::new();
    let mut sequences = BTreeSet::new();
    for e in m.of_kind(ArtifactKind::Shard) {
        let shard = rt
            .block_on(ShardReader::load(&store, &e.artifact_ref()))
            .unwrap();
        for (s, t) in shard.sequence_ids().iter().zip(shard.step_ids()) {
            assert!(seen.insert((*s, *t)), "({s}, {t}) twice");
            sequences.insert(*s);
        }
    }
    assert_eq!(
        sequences,
        (0..i64::from(spec.rollouts.sequences_per_size)).collect()
    );

    // ...and shards identical to an undisturbed run of the same spec.
    let reference = submit(&conn, &["--spec", spec_path]);
    assert_eq!(watch_json(&conn, &reference)["state"], "succeeded");
    let undisturbed = verified_manifest(&artifacts, &reference);
    assert_eq!(shard_digests(&m), shard_digests(&undisturbed));
    assert_eq!(m.dataset_counts(), undisturbed.dataset_counts());
}

/// `pushgen up` with one single-threaded worker and one single-threaded trainer.
fn one_worker_and_one_trainer(dir: &Path) -> Up {
    Up::start(
        dir,
        &[
            "--workers",
            "1",
            "--trainers",
            "1",
            "--worker-threads",
            "1",
            "--trainer-threads",
            "1",
        ],
        3,
    )
}

/// The smoke campaign with training: a trainer process leases `train`, publishes checkpoints
/// as it goes (the artifact list shows them before the campaign ends), and the report has the
/// learned policy's rows next to the baseline's and the expert's. Its evaluations are
/// randomised per trial (`[eval.randomise]`), which every policy's record and Table I name.
#[test]
fn smoke_campaign_with_a_trainer_reports_the_learned_policy() {
    let dir = tempfile::tempdir().unwrap();
    let up = one_worker_and_one_trainer(dir.path());
    let data = up.data.clone();
    let data_s = data.to_str().unwrap().to_string();
    let d = ["--data", data_s.as_str()];
    let mut spec = CampaignSpec::smoke();
    let trial_worlds = pushgen_proto::Randomisation {
        mass: [0.5, 2.0],
        centre_of_mass_shift: 0.5,
        ..pushgen_proto::Randomisation::NONE
    };
    spec.eval.randomise = Some(trial_worlds);
    let spec_path = dir.path().join("smoke-randomised-eval.toml");
    std::fs::write(&spec_path, spec.to_toml()).unwrap();
    let id = submit_and_watch(&d, &["--spec", spec_path.to_str().unwrap()]);
    let train = spec.train.unwrap();
    let m = verified_manifest(&data.join("artifacts"), &id);
    // A checkpoint every `checkpoint_every` steps, weights and metadata each.
    // Campaign checkpoint keys end in their weights' hash: `step-00000050-{sha16}.json`.
    let steps: Vec<u64> = m
        .of_kind(ArtifactKind::CheckpointMeta)
        .map(|e| pushgen_artifacts::keys::parse_checkpoint_key(&e.key).unwrap())
        .collect();
    let expected: Vec<u64> = (1..=train.steps / train.checkpoint_every)
        .map(|k| k * train.checkpoint_every)
        .collect();
    assert_eq!(steps, expected);
    assert_eq!(m.of_kind(ArtifactKind::Checkpoint).count(), expected.len());
    let report = json_of(&pushgen(&["report", &id, "--json", "--data", &data_s]));
    let learned: Vec<_> = report["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["policy"] == "learned" && !r["size_cm"].is_null())
        .collect();
    assert_eq!(
        learned.len(),
        spec.training_sizes.len() + spec.novel_sizes.len(),
        "{report:#}"
    );
    for r in learned {
        assert_eq!(r["trials"], spec.eval.trials_per_size);
    }
    // Every policy's trials ran in the drawn worlds (Table I refuses records of two kinds).
    assert_eq!(
        serde_json::from_value::<pushgen_proto::Randomisation>(
            report["trial_randomisation"].clone()
        )
        .unwrap(),
        trial_worlds,
        "{report:#}"
    );
    let policies: BTreeSet<&str> = report["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["policy"].as_str().unwrap())
        .collect();
    assert_eq!(policies, BTreeSet::from(["baseline", "expert", "learned"]));
    // Table I names the exact bytes it came from: the spec written beside it, the dataset
    // its checkpoints record, and the checkpoint every learned cell evaluated: the one of
    // lowest validation loss, here the last (of the smoke run's checkpoints at steps 50 and
    // 100, only the last step is validated).
    let artifacts = data.join("artifacts");
    let lineage = &report["lineage"];
    let spec_toml =
        std::fs::read(artifacts.join(format!("campaigns/{id}/report/spec.toml"))).unwrap();
    assert_eq!(lineage["spec_sha256"], sha256_hex(&spec_toml));
    assert_eq!(
        CampaignSpec::from_toml(std::str::from_utf8(&spec_toml).unwrap()).unwrap(),
        spec
    );
    let last_meta = m.of_kind(ArtifactKind::CheckpointMeta).last().unwrap();
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(artifacts.join(&last_meta.key)).unwrap()).unwrap();
    assert_eq!(
        lineage["dataset_sha256"],
        meta["dataset"]["manifest_sha256"]
    );
    assert_eq!(lineage["dataset_sha256"], m.dataset_sha256().as_str());
    let column = lineage["columns"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["policy"] == "learned")
        .unwrap();
    assert_eq!(column["variant"], pushgen_proto::PAPER_VARIANT);
    let built_from: Vec<(&str, &str)> = column["built_from"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| (a["key"].as_str().unwrap(), a["sha256"].as_str().unwrap()))
        .collect();
    let last_weights = m
        .of_kind(ArtifactKind::Checkpoint)
        .find(|e| e.key == last_meta.key.replace(".json", ".safetensors"))
        .unwrap();
    let relative = pushgen_artifacts::keys::campaign_relative_key;
    assert_eq!(
        built_from,
        [
            (relative(&last_meta.key), last_meta.sha256.as_str()),
            (relative(&last_weights.key), last_weights.sha256.as_str())
        ]
    );
    // Rollout strips of the learned policy, stored with the report: two training sizes and
    // one novel size at most.
    // The final checkpoint's loss curve, drawn into the report.
    let loss = m
        .of_kind(ArtifactKind::Report)
        .find(|e| e.key == format!("campaigns/{id}/report/loss.png"))
        .expect("the report has loss.png");
    let png = std::fs::read(data.join("artifacts").join(&loss.key)).unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    let strips = report_strips(&data.join("artifacts"), &m, "learned");
    assert_eq!(
        strips,
        spec.training_sizes.len().min(2) + spec.novel_sizes.len().min(1),
        "{:?}",
        m.of_kind(ArtifactKind::Report)
            .map(|e| &e.key)
            .collect::<Vec<_>>()
    );
}

/// How many `report/rollout-{policy}-*.png` files the manifest lists, each checked to be a
/// PNG on disk.
fn report_strips(artifacts: &Path, m: &Manifest, policy: &str) -> usize {
    let prefix = format!("rollout-{policy}-");
    let mut n = 0;
    for e in m.of_kind(ArtifactKind::Report) {
        let file = e.key.rsplit('/').next().unwrap();
        if file.starts_with(&prefix) && file.ends_with(".png") {
            let bytes = std::fs::read(artifacts.join(&e.key)).unwrap();
            assert!(bytes.starts_with(b"\x89PNG"), "{} is not a PNG", e.key);
            n += 1;
        }
    }
    n
}

/// [`KILL_SPEC`] with training: 400 steps, a checkpoint every 50.
fn kill_train_spec() -> String {
    format!(
        "{KILL_SPEC}\n[train]\nsteps = 400\nbatch_size = 16\ncheckpoint_every = 50\nthreads = 1\n"
    )
}

/// The checkpoints a manifest lists: `(file name, sha256)`, in key order.
fn checkpoints(m: &Manifest) -> Vec<(String, String)> {
    m.of_kind(ArtifactKind::Checkpoint)
        .map(|e| {
            let file = e.key.rsplit('/').next().unwrap().to_string();
            (file, e.sha256.clone())
        })
        .collect()
}

/// A trainer SIGKILLed after its first checkpoint: a new trainer leases `train` again once the
/// lease expires, resumes from the last published checkpoint (not from step 0), and the
/// checkpoints it writes are bit-identical to those of an undisturbed run of the same spec.
#[test]
fn killed_trainer_resumes_from_its_last_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path();
    let token = "e2e-token-trainer-kill";
    let spec_text = kill_train_spec();
    let spec = CampaignSpec::from_toml(&spec_text).unwrap();
    let spec_path = data.join("spec.toml");
    std::fs::write(&spec_path, &spec_text).unwrap();
    let spec_path = spec_path.to_str().unwrap();
    let artifacts = data.join("artifacts");
    let (_coordinator, grpc) = start_coordinator(data, token);
    let conn = ["--endpoint", grpc.as_str(), "--token", token];
    let _worker = connected(
        data,
        "pushgen-worker",
        &["--threads", "1"],
        &grpc,
        token,
        "worker",
    );
    let trainer = |name: &str| {
        let args = ["--threads", "1", "serve"];
        connected(data, "pushgen-trainer", &args, &grpc, token, name)
    };

    let victim = trainer("victim");
    let id = submit(&conn, &["--spec", spec_path]);
    // Training progress reaches the coordinator as the trainer goes: the training gauges on
    // `/metrics`, labelled with the campaign, and the train job's `JobInfo.training`.
    let metrics = metrics_address(data);
    let gauge = |text: &str, name: &str| -> Option<f64> {
        let prefix = format!("{name}{{campaign=\"{id}\"}} ");
        text.lines()
            .find_map(|l| l.strip_prefix(&prefix))?
            .trim()
            .parse()
            .ok()
    };
    let seen = wait_for("training progress on /metrics", CAMPAIGN_TIMEOUT, || {
        let text = http_get(&metrics, "/metrics").ok()?;
        let step = gauge(&text, "pushgen_training_step")?;
        (step > 0.0).then_some(text)
    });
    assert_eq!(gauge(&seen, "pushgen_training_total_steps"), Some(400.0));
    assert!(gauge(&seen, "pushgen_training_images_per_second").unwrap() > 0.0);
    let train_progress = || {
        list_jobs(&grpc, token, &id)
            .into_iter()
            .find(|j| j.kind == v1::JobKind::Train as i32)
            .and_then(|j| j.training)
    };
    let t = train_progress().expect("the train job's JobInfo has its training progress");
    assert_eq!(t.total_steps, 400);
    assert!(t.step as f64 >= gauge(&seen, "pushgen_training_step").unwrap());
    // Kill once the coordinator has registered the first checkpoint (both files): a file on
    // disk alone may not be published yet, and the next trainer would rightly start over.
    // Campaign checkpoint keys end in their weights' sha256 (`step-00000050-{sha16}`).
    let first = format!("campaigns/{id}/checkpoints/step-00000050-");
    wait_for("the first registered checkpoint", CAMPAIGN_TIMEOUT, || {
        let keys = registered_keys(&grpc, token, &id);
        let has = |ext: &str| {
            keys.iter()
                .any(|k| k.starts_with(&first) && k.ends_with(&format!(".{ext}")))
        };
        (has("json") && has("safetensors")).then_some(())
    });
    victim.signal(nix::sys::signal::Signal::SIGKILL);
    drop(victim);
    // What a zombie trainer (its lease lost, still running) would leave: a checkpoint it
    // wrote but could not register. Its key is its own (keys carry the weights' hash), and the
    // report job sweeps it away.
    let orphan_key =
        format!("campaigns/{id}/checkpoints/step-00000100-00000000deadbeef.safetensors");
    let orphan = artifacts.join(&orphan_key);
    std::fs::write(&orphan, b"a zombie's weights").unwrap();
    let _survivor = trainer("survivor");
    // The first loss-curve point (step 250, the service's validation period) reaches both.
    let with_loss = wait_for("a training loss on /metrics", CAMPAIGN_TIMEOUT, || {
        let text = http_get(&metrics, "/metrics").ok()?;
        gauge(&text, "pushgen_training_loss").map(|_| text)
    });
    assert!(gauge(&with_loss, "pushgen_training_loss").unwrap() > 0.0);
    assert!(gauge(&with_loss, "pushgen_training_validation_loss").unwrap() > 0.0);
    let t = train_progress().unwrap();
    assert!(t.loss_step >= 250 && t.validation_loss.is_some(), "{t:?}");
    assert_eq!(watch_json(&conn, &id)["state"], "succeeded");
    assert!(
        !orphan.exists(),
        "the unregistered checkpoint was not swept"
    );

    let jobs = list_jobs(&grpc, token, &id);
    let train = jobs
        .iter()
        .find(|j| j.kind == v1::JobKind::Train as i32)
        .unwrap();
    assert!(train.attempt >= 2, "train was not leased again: {train:#?}");
    let log = std::fs::read_to_string(data.join("survivor.log")).unwrap();
    let resumed = log
        .lines()
        .filter(|l| l.contains("resuming from checkpoint"))
        .find_map(|l| l.split("step=").nth(1))
        .unwrap_or_else(|| panic!("the survivor did not resume:\n{log}"));
    let step: u64 = resumed
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(step >= 50 && step.is_multiple_of(50), "resumed from {step}");
    let train_spec = spec.train.unwrap();
    let m = verified_manifest(&artifacts, &id);
    let expected: Vec<String> = (1..=train_spec.steps / train_spec.checkpoint_every)
        .map(|k| format!("step-{:08}", k * train_spec.checkpoint_every))
        .collect();
    let killed = checkpoints(&m);
    let stored: Vec<String> =
        std::fs::read_dir(artifacts.join(format!("campaigns/{id}/checkpoints")))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
    assert!(
        stored.iter().all(|f| m
            .artifacts
            .iter()
            .any(|e| e.key.ends_with(&format!("/checkpoints/{f}")))),
        "every checkpoint left in the store is registered: {stored:?}"
    );
    assert_eq!(
        killed
            .iter()
            .map(|(f, _)| f.rsplit_once('-').unwrap().0.to_string())
            .collect::<Vec<_>>(),
        expected,
        "one checkpoint a step, no orphan of the killed attempt in the manifest"
    );

    // An undisturbed run of the same spec writes the same checkpoints, bit for bit.
    let reference = submit(&conn, &["--spec", spec_path]);
    assert_eq!(watch_json(&conn, &reference)["state"], "succeeded");
    assert_eq!(
        checkpoints(&verified_manifest(&artifacts, &reference)),
        killed
    );
}

/// `pushgen up` supervises: a worker SIGKILLed while both workers hold leases is logged and
/// started again, the other processes keep running, the campaign succeeds with every
/// artifact byte-identical to an undisturbed run, and SIGTERM still stops everything.
#[test]
fn a_sigkilled_worker_is_restarted_and_the_campaign_keeps_its_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = TWO_WORKERS.to_vec();
    // Short leases, so the killed worker's job is retried within seconds.
    args.extend(["--lease-ttl-s", "3", "--heartbeat-s", "0.5"]);
    let mut up = Up::start(dir.path(), &args, 3);
    let data_s = up.data.to_str().unwrap().to_string();
    let d = ["--data", data_s.as_str()];
    let (grpc, token) = up.connection();
    let id = submit(&d, &["--preset", "smoke", "--no-train"]);

    // Kill worker-0 while both workers hold a lease, so that it takes a job with it.
    let both_busy = wait_for("both workers holding a lease", CAMPAIGN_TIMEOUT, || {
        let jobs = list_jobs(&grpc, &token, &id);
        let holders: BTreeSet<&str> = jobs
            .iter()
            .filter(|j| j.state == v1::JobState::Leased as i32)
            .map(|j| j.worker_id.as_str())
            .collect();
        let over = jobs.iter().all(|j| {
            [
                v1::JobState::Succeeded,
                v1::JobState::Failed,
                v1::JobState::Cancelled,
            ]
            .iter()
            .any(|s| j.state == *s as i32)
        });
        (holders.len() >= 2 || over).then_some(holders.len() >= 2)
    });
    assert!(
        both_busy,
        "the campaign ended before both workers held a lease"
    );
    let victim = up.child_named("worker-0").expect("worker-0 runs");
    let others: Vec<i32> = up.children().into_iter().filter(|p| *p != victim).collect();
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(victim),
        nix::sys::signal::Signal::SIGKILL,
    )
    .unwrap();
    let exit = up.wait_for_line("pushgen: worker-0 exited ", Duration::from_secs(60));
    assert!(
        exit.starts_with("(signal: 9 (SIGKILL)); restarting it in 1s"),
        "{exit}"
    );
    let restarted: i32 = up
        .wait_for_line("pushgen: worker-0 restarted (pid ", Duration::from_secs(60))
        .trim_end_matches(')')
        .parse()
        .unwrap();
    // The launcher prints the pid as soon as the spawn returns; the child's command line can
    // lag that by a moment on a loaded machine, so wait (bounded) for it to show.
    wait_for(
        "the restarted worker-0 among the children",
        Duration::from_secs(10),
        || (up.child_named("worker-0") == Some(restarted)).then_some(()),
    );
    assert_eq!(watch_json(&d, &id)["state"], "succeeded");
    // The coordinator and the other worker were never restarted.
    assert!(
        others.iter().all(|p| up.children().contains(p)),
        "{}",
        up.log_text()
    );
    let jobs = list_jobs(&grpc, &token, &id);
    assert!(
        jobs.iter().any(|j| j.attempt >= 2),
        "no job was leased again: {jobs:#?}"
    );

    // An undisturbed run of the same spec: the same artifacts, byte for byte.
    let reference = submit_and_watch(&d, &["--preset", "smoke", "--no-train"]);
    let artifacts = up.data.join("artifacts");
    assert_eq!(
        manifest_digests(&verified_manifest(&artifacts, &id)),
        manifest_digests(&verified_manifest(&artifacts, &reference))
    );
    stop_with_sigterm(&mut up);
}

/// The smoke campaign with one DAgger round: 4 learned-policy sequences of its training
/// size and of one extra size (6x20, with its own expert) in 2 `dagger` jobs each, then 20
/// more training steps.
fn dagger_spec() -> CampaignSpec {
    let mut spec = CampaignSpec::smoke();
    spec.name = "smoke-dagger".into();
    spec.dagger = Some(pushgen_proto::DaggerSpec {
        rounds: 1,
        sequences_per_size: 4,
        sequences_per_job: 2,
        steps: 20,
        learning_rate: None,
        extra_sizes: vec![pushgen_sim::CuboidSize::parse_cm("6x20").unwrap()],
    });
    spec
}

/// Checkpoint relative key -> sha256, weights and metadata.
fn checkpoint_digests(m: &Manifest) -> BTreeMap<String, String> {
    m.of_kind(ArtifactKind::Checkpoint)
        .chain(m.of_kind(ArtifactKind::CheckpointMeta))
        .map(|e| {
            (
                pushgen_artifacts::keys::campaign_relative_key(&e.key).to_string(),
                e.sha256.clone(),
            )
        })
        .collect()
}

#[test]
fn a_dagger_round_adds_expert_labelled_learned_policy_pairs_and_reruns_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let up = one_worker_and_one_trainer(dir.path());
    let data = up.data.clone();
    let data_s = data.to_str().unwrap().to_string();
    let d = ["--data", data_s.as_str()];
    let spec = dagger_spec();
    let spec_path = dir.path().join("dagger.toml");
    std::fs::write(&spec_path, spec.to_toml()).unwrap();
    let spec_arg = ["--spec", spec_path.to_str().unwrap()];
    let id = submit_and_watch(&d, &spec_arg);
    let artifacts = data.join("artifacts");
    let m = verified_manifest(&artifacts, &id);

    // The round's shards lie where the contract puts them, one a job.
    let shards = shard_digests(&m);
    let dagger: Vec<&String> = shards.keys().filter(|k| k.contains("dagger")).collect();
    assert_eq!(
        dagger,
        [
            "shards/dagger-1/6x14/000000-000002.safetensors",
            "shards/dagger-1/6x14/000002-000004.safetensors",
            "shards/dagger-1/6x20/000000-000002.safetensors",
            "shards/dagger-1/6x20/000002-000004.safetensors"
        ]
    );
    // The extra size has an expert of its own and no expert rollouts or evaluations.
    assert!(
        shards
            .keys()
            .filter(|k| k.contains("6x20"))
            .all(|k| k.starts_with("shards/dagger-1/"))
    );
    assert!(
        m.artifacts
            .iter()
            .all(|e| !e.key.contains("/eval/") || !e.key.contains("6x20"))
    );

    // Every pair is labelled by its size's expert: the Q-values of its state and the push of
    // its greedy action.
    let store = ArtifactStore::open(artifacts.to_str().unwrap()).unwrap();
    let mut departures = 0;
    let mut records = 0;
    for key in &dagger {
        let size = pushgen_sim::CuboidSize::parse_cm(key.split('/').nth(2).unwrap()).unwrap();
        let expert_entry = m
            .of_kind(ArtifactKind::Expert)
            .find(|e| e.key.contains(&format!("/experts/{size}/")))
            .unwrap_or_else(|| panic!("the manifest lists no expert of {size}"));
        let expert = runtime()
            .block_on(pushgen_artifacts::read_expert(
                &store,
                &expert_entry.artifact_ref(),
                pushgen_sim::Body::new(spec.shape, size),
            ))
            .unwrap();
        let world = pushgen_sim::PushWorld::new(
            pushgen_sim::CuboidParams::of(pushgen_sim::Body::new(spec.shape, size)),
            pushgen_sim::PhysicsParams::default(),
        )
        .unwrap();
        let full = format!("campaigns/{id}/{key}");
        let shard =
            ShardReader::parse(&full, &std::fs::read(artifacts.join(&full)).unwrap()).unwrap();
        assert!(!shard.is_empty(), "{key} holds no pair");
        let mut previous: Option<pushgen_artifacts::ShardRecord<'_>> = None;
        for r in shard.records() {
            records += 1;
            let s = r.state_index as usize;
            assert_eq!(r.q_values[..], expert.q[s * 8..(s + 1) * 8], "{key}");
            let action = pushgen_sim::PushAction::ALL[expert.policy[s] as usize];
            match action.fixed_displacement() {
                Some(push) => assert_eq!(r.action, [push.x as f32, push.y as f32]),
                None => {
                    let len = (r.action[0] as f64).hypot(r.action[1] as f64);
                    assert!((len - action.nominal_length()).abs() < 1e-6);
                }
            }
            if r.step_id == 0 {
                // A sequence starts from the round's own seeded start, not an expert
                // rollout's.
                let protocol = spec.dagger_protocol(size, 1);
                let start = pushgen_sim::evaluation::initial_scene(
                    &world,
                    &protocol,
                    r.sequence_id as usize,
                );
                assert_eq!(r.state, pushgen_artifacts::shard::state_vector(&start));
                let expert_start = pushgen_sim::evaluation::initial_scene(
                    &world,
                    &spec.rollout_protocol(size),
                    r.sequence_id as usize,
                );
                assert_ne!(start, expert_start);
            } else if let Some(p) = &previous {
                // The fingertip moved by the learner's push; count those that were not
                // the expert's label.
                let moved = [r.state[3] - p.state[3], r.state[4] - p.state[4]];
                let off = (moved[0] - p.action[0]).hypot(moved[1] - p.action[1]);
                departures += (off > 1e-3) as usize;
            }
            previous = Some(r);
        }
    }
    assert!(
        departures > 0,
        "every one of the {records} DAgger pairs followed the expert: these are not the learned policy's states"
    );

    // Round 1 trains on after round 0: its checkpoint at 100 + 20 steps starts from round
    // 0's chosen (here its last) checkpoint, on a dataset with the DAgger shards.
    let metas: Vec<_> = m.of_kind(ArtifactKind::CheckpointMeta).collect();
    let steps: Vec<u64> = metas
        .iter()
        .map(|e| pushgen_artifacts::keys::parse_checkpoint_key(&e.key).unwrap())
        .collect();
    assert_eq!(steps, [50, 100, 120]);
    let meta_json = |e: &pushgen_artifacts::ManifestEntry| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(artifacts.join(&e.key)).unwrap()).unwrap()
    };
    let (round0, round1) = (meta_json(metas[1]), meta_json(metas[2]));
    assert_eq!(round1["parent_weights_sha256"], round0["weights_sha256"]);
    assert_eq!(round1["training"]["first_step"], 100);
    assert_eq!(round0["dataset"]["shards"], 2);
    assert_eq!(round1["dataset"]["shards"], 6);
    assert_ne!(
        round1["dataset"]["manifest_sha256"],
        round0["dataset"]["manifest_sha256"]
    );
    // Its loss curve continues round 0's.
    let curve = round1["losses"].as_array().unwrap();
    assert_eq!(
        curve[..round0["losses"].as_array().unwrap().len()],
        round0["losses"].as_array().unwrap()[..]
    );

    // Table I names the variant.
    let report = json_of(&pushgen(&["report", &id, "--json", "--data", &data_s]));
    let column = report["lineage"]["columns"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["policy"] == "learned")
        .unwrap()
        .clone();
    assert_eq!(column["variant"], spec.learned_variant().unwrap().as_str());
    assert!(column["variant"].as_str().unwrap().contains("DAgger"));

    // The same spec again: the same bytes, DAgger shards and checkpoints included.
    let again = submit_and_watch(&d, &spec_arg);
    let m2 = verified_manifest(&artifacts, &again);
    assert_eq!(shard_digests(&m2), shards);
    assert_eq!(checkpoint_digests(&m2), checkpoint_digests(&m));
    drop(up);
}
