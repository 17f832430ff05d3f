//! A small pushgen deployment for the fault tests: a `pushgen-coordinator serve` (SQLite file,
//! any artifact store URL, short leases) and `pushgen-worker`s with extra
//! environment (an S3 endpoint and its credentials), with the CLI calls the tests make on them
//! and the digests of a campaign's artifacts, to compare two runs.

use crate::{Proc, bin, json_of, pushgen, wait_for};
use pushgen_artifacts::{ArtifactStore, Manifest, verify_manifest};
use pushgen_proto::v1;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

/// A coordinator process, its token and its gRPC endpoint.
pub struct Cluster {
    /// The coordinator.
    pub coordinator: Proc,
    /// `http://host:port` of its gRPC listener.
    pub endpoint: String,
    /// The bearer token.
    pub token: String,
    /// The environment its workers get.
    env: Vec<(String, String)>,
}

impl Cluster {
    /// Starts `pushgen-coordinator serve` on a free loopback port with its SQLite file, token
    /// and logs under `data`, artifacts at `artifacts` (a path or a URL), 2 s leases
    /// (heartbeats every 0.3 s) and the default retries (4 attempts, backoff 1 s doubling, so
    /// a fault of some seconds cannot use up a job's attempts); `env` is set for it and
    /// for every worker [`Cluster::worker`] starts. Returns once it listens.
    pub fn start(data: &Path, artifacts: &str, env: &[(&str, &str)]) -> Self {
        let token = format!("e2e-token-{}", std::process::id());
        let token_file = data.join("token");
        std::fs::write(&token_file, &token).unwrap();
        let ready = data.join("ready.json");
        let db = format!("sqlite://{}", data.join("jobs.db").display());
        let mut all_env = vec![("RUST_LOG", "info")];
        all_env.extend_from_slice(env);
        let coordinator = Proc::start_with_env(
            "coordinator",
            &bin("pushgen-coordinator"),
            &[
                "serve",
                "--db",
                &db,
                "--artifacts",
                artifacts,
                "--listen",
                "127.0.0.1:0",
                "--metrics-listen",
                "127.0.0.1:0",
                "--token-file",
                token_file.to_str().unwrap(),
                "--ready-file",
                ready.to_str().unwrap(),
                "--lease-ttl-s",
                "2",
                "--heartbeat-s",
                "0.3",
            ],
            &all_env,
            &data.join("coordinator.log"),
        );
        let grpc = wait_for("the coordinator", Duration::from_secs(60), || {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&ready).ok()?).ok()?;
            Some(v["grpc"].as_str()?.to_string())
        });
        Self {
            coordinator,
            endpoint: format!("http://{grpc}"),
            token,
            env: env
                .iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect(),
        }
    }

    /// `pushgen-worker --threads 1 --name NAME`, logging at info level to `data/{name}.log`.
    pub fn worker(&self, data: &Path, name: &str) -> Proc {
        let mut env: Vec<(&str, &str)> = vec![("RUST_LOG", "info")];
        env.extend(self.env.iter().map(|(k, v)| (k.as_str(), v.as_str())));
        Proc::start_with_env(
            name,
            &bin("pushgen-worker"),
            &[
                "--threads",
                "1",
                "--endpoint",
                &self.endpoint,
                "--token",
                &self.token,
                "--name",
                name,
            ],
            &env,
            &data.join(format!("{name}.log")),
        )
    }

    /// `pushgen submit ARGS...` (`--preset smoke --no-train`, ...): the campaign id.
    pub fn submit(&self, args: &[&str]) -> String {
        let mut all = vec![
            "submit",
            "--endpoint",
            &self.endpoint,
            "--token",
            &self.token,
        ];
        all.extend_from_slice(args);
        let out = pushgen(&all);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap().trim().to_string()
    }

    /// `pushgen status ID --json`.
    pub fn status(&self, id: &str) -> serde_json::Value {
        json_of(&pushgen(&[
            "status",
            id,
            "--json",
            "--endpoint",
            &self.endpoint,
            "--token",
            &self.token,
        ]))
    }

    /// Polls `pushgen status` until campaign `id` ends (succeeded, failed or cancelled), at
    /// most `timeout`: its last status.
    pub fn wait_until_done(&self, id: &str, timeout: Duration) -> serde_json::Value {
        wait_for(&format!("campaign {id} to end"), timeout, || {
            let s = self.status(id);
            matches!(
                s["state"].as_str(),
                Some("succeeded" | "failed" | "cancelled")
            )
            .then_some(s)
        })
    }

    /// The jobs of campaign `id`, from the coordinator.
    pub fn jobs(&self, id: &str) -> Vec<v1::JobInfo> {
        list_jobs(&self.endpoint, &self.token, id)
    }
}

/// The jobs of campaign `id`, from the coordinator at `endpoint`.
pub fn list_jobs(endpoint: &str, token: &str, id: &str) -> Vec<v1::JobInfo> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut c = pushgen_proto::connect_campaigns(endpoint, token, None)
            .await
            .unwrap();
        c.list_jobs(v1::ListJobsRequest {
            campaign_id: id.to_string(),
            state: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
    })
}

/// Every artifact of campaign `id` in `store` (manifest verified against the store): key
/// relative to the campaign -> sha256.
pub fn artifact_digests(store: &ArtifactStore, id: &str) -> BTreeMap<String, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let m = rt.block_on(async {
        let m = Manifest::read_campaign(store, id).await.unwrap();
        verify_manifest(store, &m).await.unwrap();
        m
    });
    manifest_digests(&m)
}

/// Every artifact of manifest `m`: key relative to the campaign -> sha256.
pub fn manifest_digests(m: &Manifest) -> BTreeMap<String, String> {
    let prefix = format!("campaigns/{}/", m.campaign_id);
    m.artifacts
        .iter()
        .map(|e| {
            let key = e.key.strip_prefix(&prefix).unwrap_or(&e.key).to_string();
            (key, e.sha256.clone())
        })
        .collect()
}
