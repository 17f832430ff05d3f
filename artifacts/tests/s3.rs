//! The artifact path (put, get_verified, list, manifest, verify, corruption) against an
//! S3-compatible server on loopback: `PUSHGEN_TEST_S3_ENDPOINT` when set (scripts/moto-test.sh
//! sets it), else a `moto_server` from `.venv` that this test starts on port 0 and kills; and
//! publish-once puts there (`If-None-Match: *`, which moto answers with 412 once the key
//! exists).
//! Skips with a notice when neither is available; fails instead when `PUSHGEN_REQUIRE_S3=1`.

mod common;

use pushgen_artifacts::{ArtifactKind, ArtifactStore, Error};
use pushgen_e2e::s3::S3Server;
use std::time::Duration;
use tokio::process::Command;

const BUCKET: &str = "pushgen-test";

/// The S3 server and its bucket, or `None` after saying why `test` is skipped.
fn server(test: &str) -> Option<S3Server> {
    match S3Server::start() {
        Ok(s) => {
            s.create_bucket(BUCKET).unwrap();
            Some(s)
        }
        Err(msg) => {
            pushgen_e2e::skip_or_fail("PUSHGEN_REQUIRE_S3", test, &msg);
            None
        }
    }
}

#[tokio::test]
async fn s3_store_passes_the_artifact_path() {
    let result = tokio::time::timeout(Duration::from_secs(240), async {
        let Some(s3) = server("s3_store_passes_the_artifact_path") else {
            return;
        };
        let endpoint = s3.endpoint.clone();
        let opts = S3Server::options(&endpoint, None);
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

/// Publish once on S3: the create-only put reaches the server as a conditional `PutObject`,
/// so of two stores writing one key, the second with other bytes is refused and the object
/// keeps the first bytes; the same bytes again are fine.
#[tokio::test]
async fn s3_puts_publish_once() {
    let Some(s3) = server("s3_puts_publish_once") else {
        return;
    };
    let opts = S3Server::options(&s3.endpoint, None);
    let url = format!("s3://{BUCKET}/once/{}", std::process::id());
    let (first, second) = (
        ArtifactStore::open_with(&url, &opts).unwrap(),
        ArtifactStore::open_with(&url, &opts).unwrap(),
    );
    let key = "campaigns/c/checkpoints/step-00000050.safetensors";
    let published = first
        .put(
            key,
            b"weights of run 1".to_vec(),
            ArtifactKind::Checkpoint,
            50,
        )
        .await
        .unwrap();
    assert_eq!(
        second
            .put(
                key,
                b"weights of run 1".to_vec(),
                ArtifactKind::Checkpoint,
                50
            )
            .await
            .unwrap(),
        published
    );
    match second
        .put(
            key,
            b"weights of run 2".to_vec(),
            ArtifactKind::Checkpoint,
            50,
        )
        .await
    {
        Err(Error::AlreadyPublished {
            key: k,
            existing_sha256,
            ..
        }) => {
            assert_eq!(k, key);
            assert_eq!(existing_sha256, published.sha256);
        }
        other => panic!("S3 let a published key change: {other:?}"),
    }
    assert_eq!(
        first.get_verified(&published).await.unwrap().as_ref(),
        b"weights of run 1"
    );
}
