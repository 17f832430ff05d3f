//! A coordinator on loopback (port 0) for the tests that talk to it over gRPC and HTTP: a
//! fresh SQLite store in a temporary directory, the gRPC and metrics listeners, and a stop
//! signal. [`Running::shutdown`] stops it and waits for `run` to return; a test that panics
//! first ends its runtime, which ends the server with it. [`http_get`] reads the metrics
//! port.

use pushgen_coordinator::{Config, store};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::oneshot;

/// A running coordinator.
pub struct Running {
    /// The gRPC address.
    pub grpc: SocketAddr,
    /// The metrics HTTP address.
    pub metrics: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), pushgen_coordinator::ServerError>>,
    _dir: tempfile::TempDir,
}

impl Running {
    /// Starts a coordinator with `token` and `artifact_root`, its configuration adjusted by
    /// `configure` (TTLs, retries, TLS).
    pub async fn start(
        token: &str,
        artifact_root: &str,
        configure: impl FnOnce(&mut Config),
    ) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}", dir.path().join("c.db").display());
        let mut config = Config::new(store::open(&url).await.unwrap(), token, artifact_root);
        configure(&mut config);
        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let metrics = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (g, m) = (grpc.local_addr().unwrap(), metrics.local_addr().unwrap());
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(pushgen_coordinator::run(
            grpc,
            Some(metrics),
            config,
            async {
                let _ = stopped.await;
            },
        ));
        Self {
            grpc: g,
            metrics: m,
            stop: Some(stop),
            task,
            _dir: dir,
        }
    }

    /// Stops the coordinator and checks that `run` returned `Ok` within 10 s.
    pub async fn shutdown(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(Duration::from_secs(10), self.task)
            .await
            .expect("server stops within 10 s")
            .unwrap()
            .unwrap();
    }
}

/// `GET path` with an optional `Authorization` value: (status code, body).
pub async fn http_get(addr: SocketAddr, path: &str, authorization: Option<&str>) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = authorization
        .map(|a| format!("Authorization: {a}\r\n"))
        .unwrap_or_default();
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n").as_bytes(),
    )
    .await
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    let (head, body) = out.split_once("\r\n\r\n").unwrap();
    let code = head.split(' ').nth(1).unwrap().parse().unwrap();
    (code, body.to_string())
}
