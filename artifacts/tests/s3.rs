//! The artifact path (put, get_verified, list, manifest, verify, corruption) against an
//! S3-compatible server on loopback: `PUSHGEN_TEST_S3_ENDPOINT` when set (scripts/moto-test.sh
//! sets it), else a `moto_server` from `.venv` that this test starts on port 0 and kills.
//! Skips with a notice when neither is available; fails instead when `PUSHGEN_REQUIRE_S3=1`.

mod common;

use pushgen_artifacts::{ArtifactStore, S3Options};
use std::path::PathBuf;
use std::process::Stdio;
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::process::{Child, Command};

const BUCKET: &str = "pushgen-test";

/// A moto server this test started; killed when dropped.
struct Moto {
    _child: Child,
    endpoint: String,
}

async fn start_moto() -> Result<Moto, String> {
    let bin = std::env::var_os("PUSHGEN_MOTO_SERVER")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/moto_server")
        });
    if !bin.exists() {
        return Err(format!(
            "no S3 endpoint: PUSHGEN_TEST_S3_ENDPOINT is unset and {} is missing (run scripts/setup-python.sh)",
            bin.display()
        ));
    }
    let mut child = Command::new(&bin)
        .args(["-H", "127.0.0.1", "-p", "0"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| format!("cannot start {}: {e}", bin.display()))?;
    // Werkzeug announces "Running on http://127.0.0.1:PORT"; keep draining both pipes after.
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<String>();
    let out = child.stdout.take().unwrap();
    let err = child.stderr.take().unwrap();
    for pipe in [
        Box::new(out) as Box<dyn tokio::io::AsyncRead + Unpin + Send>,
        Box::new(err),
    ] {
        let tx = tx.clone();
        tokio::spawn(async move {
            let mut lines = BufReader::new(pipe).lines();
            while let Ok(Some(l)) = lines.next_line().await {
                let _ = tx.send(l);
            }
        });
    }
    drop(tx);
    let found = tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(line) = rx.recv().await {
            if let Some(i) = line.find("http://127.0.0.1:") {
                let url: String = line[i..]
                    .chars()
                    .take_while(|c| !c.is_whitespace())
                    .collect();
                return Some(url);
            }
        }
        None
    })
    .await;
    match found {
        Ok(Some(endpoint)) => Ok(Moto {
            _child: child,
            endpoint,
        }),
        Ok(None) => Err("moto_server exited before it listened".into()),
        Err(_) => Err("moto_server did not listen within 60 s".into()),
    }
}

/// Creates the bucket with a plain `PUT /bucket` (moto does not check signatures).
async fn create_bucket(endpoint: &str) -> Result<(), String> {
    let host = endpoint
        .strip_prefix("http://")
        .ok_or("the endpoint must be http://")?
        .trim_end_matches('/');
    let mut s = tokio::net::TcpStream::connect(host)
        .await
        .map_err(|e| format!("cannot connect to {host}: {e}"))?;
    let req = format!(
        "PUT /{BUCKET} HTTP/1.1\r\nHost: {host}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    );
    s.write_all(req.as_bytes())
        .await
        .map_err(|e| e.to_string())?;
    let mut resp = String::new();
    s.read_to_string(&mut resp)
        .await
        .map_err(|e| e.to_string())?;
    let status = resp.split_whitespace().nth(1).unwrap_or("");
    // 409: the bucket exists already (an earlier run against the same server).
    if status == "200" || status == "409" {
        Ok(())
    } else {
        Err(format!(
            "creating bucket {BUCKET} answered {:?}",
            resp.lines().next()
        ))
    }
}

#[tokio::test]
async fn s3_store_passes_the_artifact_path() {
    let result = tokio::time::timeout(Duration::from_secs(240), async {
        let mut _moto = None;
        let endpoint = match std::env::var("PUSHGEN_TEST_S3_ENDPOINT") {
            Ok(e) if !e.is_empty() => e,
            _ => match start_moto().await {
                Ok(m) => {
                    let e = m.endpoint.clone();
                    _moto = Some(m);
                    e
                }
                Err(msg) => {
                    return common::skip_or_fail(
                        "PUSHGEN_REQUIRE_S3",
                        "s3_store_passes_the_artifact_path",
                        &msg,
                    );
                }
            },
        };
        create_bucket(&endpoint).await.unwrap();
        let opts = S3Options {
            endpoint: Some(endpoint.clone()),
            region: Some("us-east-1".into()),
            access_key_id: Some("test".into()),
            secret_access_key: Some("test".into()),
            allow_http: Some(true),
        };
        let run = std::process::id();
        // With a prefix (PrefixStore) and at the bucket's root.
        let prefixed =
            ArtifactStore::open_with(&format!("s3://{BUCKET}/runs/{run}"), &opts).unwrap();
        common::exercise_store(&prefixed, "s3a").await;
        let root = ArtifactStore::open_with(&format!("s3://{BUCKET}"), &opts).unwrap();
        common::exercise_store(&root, &format!("s3b{run}")).await;
        // The prefixed store's objects sit under the prefix at the bucket's root.
        let under = root
            .list(&format!("runs/{run}/campaigns/s3a"))
            .await
            .unwrap();
        assert!(
            !under.is_empty(),
            "prefixed objects are not under runs/{run}/"
        );
        // The same path with the store configured only by the usual AWS_* variables, in a
        // child process (this process's environment stays as it is).
        let out = tokio::time::timeout(
            Duration::from_secs(120),
            Command::new(std::env::current_exe().unwrap())
                .args([
                    "--exact",
                    "s3_store_from_aws_env",
                    "--ignored",
                    "--nocapture",
                ])
                .env("PUSHGEN_S3_ENV_CHILD", "1")
                .env("AWS_ENDPOINT_URL", &endpoint)
                .env("AWS_ACCESS_KEY_ID", "test")
                .env("AWS_SECRET_ACCESS_KEY", "test")
                .env("AWS_REGION", "us-east-1")
                .env_remove("AWS_ALLOW_HTTP")
                .kill_on_drop(true)
                .output(),
        )
        .await
        .expect("the AWS_* child ran past 120 s")
        .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() && text.contains("AWS_* store passed"),
            "{text}"
        );
        eprintln!("s3 artifact path passed against {endpoint}");
    })
    .await;
    result.expect("the S3 test ran past 240 s");
}

/// Run by `s3_store_passes_the_artifact_path` in a child process with `AWS_ENDPOINT_URL` and
/// credentials set: `ArtifactStore::open` alone must find the server (plain HTTP allowed
/// because the endpoint is `http://`).
#[tokio::test]
#[ignore = "run as a child of s3_store_passes_the_artifact_path, with AWS_* set"]
async fn s3_store_from_aws_env() {
    if std::env::var("PUSHGEN_S3_ENV_CHILD").as_deref() != Ok("1") {
        eprintln!("s3_store_from_aws_env: only meaningful as a child of the S3 test");
        return;
    }
    let store = ArtifactStore::open(&format!("s3://{BUCKET}/env/{}", std::process::id())).unwrap();
    common::exercise_store(&store, "env").await;
    eprintln!("AWS_* store passed");
}
