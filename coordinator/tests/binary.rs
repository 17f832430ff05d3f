//! The `pushgen-coordinator serve` binary as a launcher uses it: port 0, `--ready-file`,
//! a token file, a gRPC call, then SIGTERM and a clean exit.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_writes_its_addresses_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "tok-123\n").unwrap();
    let ready = dir.path().join("ready.json");
    let mut child = Command::new(env!("CARGO_BIN_EXE_pushgen-coordinator"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "127.0.0.1:0",
        ])
        .arg("--db")
        .arg(format!("sqlite://{}", dir.path().join("jobs.db").display()))
        .arg("--artifacts")
        .arg(dir.path().join("artifacts"))
        .arg("--token-file")
        .arg(&token_file)
        .arg("--ready-file")
        .arg(&ready)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let addrs: serde_json::Value = loop {
        if let Ok(text) = std::fs::read_to_string(&ready) {
            break serde_json::from_str(&text).unwrap();
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no ready file after 30 s"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the coordinator exited early: {status}");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let grpc = addrs["grpc"].as_str().unwrap();
    assert!(addrs["metrics"].as_str().unwrap().starts_with("127.0.0.1:"));
    let mut c = pushgen_proto::connect_campaigns(grpc, "tok-123", None)
        .await
        .unwrap();
    let r = c
        .list_campaigns(pushgen_proto::v1::ListCampaignsRequest::default())
        .await
        .unwrap();
    assert!(r.into_inner().campaigns.is_empty());
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let start = Instant::now();
    let code = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "still running 20 s after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert!(code.success(), "exit status {code}");
}
