//! S3 for the tests: a `moto_server` on loopback (or the server `PUSHGEN_TEST_S3_ENDPOINT`
//! names), buckets made on it, and [`TcpProxy`], a TCP proxy in front of it that a test cuts
//! (connections refused, open ones closed) and restores on the same port: an S3 outage whose
//! server keeps its objects, since moto keeps them in memory and would lose them if stopped.

use crate::Proc;
use pushgen_artifacts::S3Options;
use pushgen_artifacts::store::S3Retry;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// An S3-compatible server on loopback; a `moto_server` this started is killed when dropped.
pub struct S3Server {
    _moto: Option<Proc>,
    log: Option<PathBuf>,
    /// `http://127.0.0.1:PORT`.
    pub endpoint: String,
}

impl S3Server {
    /// The server `PUSHGEN_TEST_S3_ENDPOINT` names when set (scripts/moto-server.sh sets it),
    /// else a `moto_server` (`PUSHGEN_MOTO_SERVER`, default `.venv/bin/moto_server`) started
    /// on a free port; `Err` says why neither is available.
    pub fn start() -> Result<Self, String> {
        if let Ok(e) = std::env::var("PUSHGEN_TEST_S3_ENDPOINT")
            && !e.is_empty()
        {
            return Ok(Self {
                _moto: None,
                log: None,
                endpoint: e.trim_end_matches('/').to_string(),
            });
        }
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
        static STARTED: AtomicU64 = AtomicU64::new(0);
        let log = std::env::temp_dir().join(format!(
            "pushgen-moto-{}-{}.log",
            std::process::id(),
            STARTED.fetch_add(1, Ordering::Relaxed)
        ));
        let moto = Proc::start("moto_server", &bin, &["-H", "127.0.0.1", "-p", "0"], &log);
        // Werkzeug announces "Running on http://127.0.0.1:PORT".
        let deadline = Instant::now() + Duration::from_secs(60);
        let endpoint = loop {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            if let Some(i) = text.find("http://127.0.0.1:") {
                break text[i..]
                    .chars()
                    .take_while(|c| !c.is_whitespace())
                    .collect::<String>();
            }
            if Instant::now() > deadline {
                let _ = std::fs::remove_file(&log);
                return Err(format!("moto_server did not listen within 60 s:\n{text}"));
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        Ok(Self {
            _moto: Some(moto),
            log: Some(log),
            endpoint,
        })
    }

    /// Store options for this server (moto's dummy credentials), reached at `endpoint` (the
    /// server's own, or a [`TcpProxy`]'s), with `retry` bounds (`None`: the default).
    pub fn options(endpoint: &str, retry: Option<S3Retry>) -> S3Options {
        S3Options {
            endpoint: Some(endpoint.to_string()),
            region: Some("us-east-1".into()),
            access_key_id: Some("test".into()),
            secret_access_key: Some("test".into()),
            allow_http: Some(true),
            retry,
        }
    }

    /// `host:port` of the server.
    pub fn addr(&self) -> &str {
        self.endpoint.trim_start_matches("http://")
    }

    /// Creates `bucket` with a plain `PUT /bucket` (moto does not check signatures); a bucket
    /// that exists already (an earlier run against the same server) is fine.
    pub fn create_bucket(&self, bucket: &str) -> Result<(), String> {
        let host = self.addr();
        let mut s =
            TcpStream::connect(host).map_err(|e| format!("cannot connect to {host}: {e}"))?;
        s.set_read_timeout(Some(Duration::from_secs(30)))
            .map_err(|e| e.to_string())?;
        write!(
            s,
            "PUT /{bucket} HTTP/1.1\r\nHost: {host}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
        )
        .map_err(|e| e.to_string())?;
        let mut resp = String::new();
        s.read_to_string(&mut resp).map_err(|e| e.to_string())?;
        match resp.split_whitespace().nth(1) {
            Some("200" | "409") => Ok(()),
            _ => Err(format!(
                "creating bucket {bucket} answered {:?}",
                resp.lines().next()
            )),
        }
    }
}

impl Drop for S3Server {
    fn drop(&mut self) {
        if let Some(log) = &self.log {
            let _ = std::fs::remove_file(log);
        }
    }
}

/// What the proxy's threads share.
struct ProxyState {
    /// Both ends of every open connection, closed by [`TcpProxy::cut`].
    open: Mutex<Vec<TcpStream>>,
    /// Bumped by every cut: an accept loop of an older generation stops.
    generation: AtomicU64,
    /// The proxy is dropped: every thread stops.
    stopped: AtomicBool,
    /// The first [`CAPTURE_LIMIT`] bytes clients sent, for checking request headers.
    captured: Mutex<Vec<u8>>,
    /// Connections accepted so far.
    accepted: AtomicU64,
}

/// How many bytes of client traffic [`TcpProxy::client_bytes`] keeps.
const CAPTURE_LIMIT: usize = 4 << 20;

/// A TCP proxy on `127.0.0.1` in front of `upstream`: while cut, its port refuses
/// connections and the connections it had are closed; restored, it listens on the same port
/// again. Its threads stop when it is dropped.
pub struct TcpProxy {
    addr: SocketAddr,
    upstream: String,
    state: Arc<ProxyState>,
}

impl TcpProxy {
    /// Starts a proxy on a free port in front of `upstream` (`host:port`).
    pub fn start(upstream: &str) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").expect("binding the proxy");
        let proxy = Self {
            addr: listener.local_addr().unwrap(),
            upstream: upstream.to_string(),
            state: Arc::new(ProxyState {
                open: Mutex::new(Vec::new()),
                generation: AtomicU64::new(0),
                stopped: AtomicBool::new(false),
                captured: Mutex::new(Vec::new()),
                accepted: AtomicU64::new(0),
            }),
        };
        proxy.serve(listener);
        proxy
    }

    /// `http://127.0.0.1:PORT`.
    pub fn endpoint(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Connections accepted so far.
    pub fn accepted(&self) -> u64 {
        self.state.accepted.load(Ordering::Relaxed)
    }

    /// The first 4 MiB that clients sent through the proxy.
    pub fn client_bytes(&self) -> Vec<u8> {
        self.state.captured.lock().unwrap().clone()
    }

    /// Stops listening (new connections are refused) and closes every open connection.
    pub fn cut(&self) {
        self.state.generation.fetch_add(1, Ordering::SeqCst);
        // Closing also ends the copying threads, whose clones go with them.
        for s in self.state.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
        // The accept loop drops its listener within one poll; wait until the port refuses.
        let deadline = Instant::now() + Duration::from_secs(10);
        while TcpStream::connect(self.addr).is_ok() {
            assert!(
                Instant::now() < deadline,
                "the proxy on {} still accepts 10 s after the cut",
                self.addr
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Listens on the same port again (retrying the bind for 10 s at most).
    pub fn restore(&self) {
        let deadline = Instant::now() + Duration::from_secs(10);
        let listener = loop {
            match TcpListener::bind(self.addr) {
                Ok(l) => break l,
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => panic!("the proxy cannot listen on {} again: {e}", self.addr),
            }
        };
        self.serve(listener);
    }

    /// Accepts on `listener` (polling, so that a cut can stop it) until the next cut.
    fn serve(&self, listener: TcpListener) {
        listener.set_nonblocking(true).unwrap();
        let state = self.state.clone();
        let upstream = self.upstream.clone();
        let generation = state.generation.load(Ordering::SeqCst);
        std::thread::spawn(move || {
            while !state.stopped.load(Ordering::SeqCst)
                && state.generation.load(Ordering::SeqCst) == generation
            {
                match listener.accept() {
                    Ok((client, _)) => {
                        state.accepted.fetch_add(1, Ordering::Relaxed);
                        let _ = client.set_nonblocking(false);
                        match TcpStream::connect(&upstream) {
                            Ok(server) => Self::pipe(&state, generation, client, server),
                            Err(_) => drop(client),
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(2));
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(2)),
                }
            }
        });
    }

    /// Copies bytes both ways between `client` and `server` until either side closes; a
    /// connection accepted just as a cut came (`generation` is past) is closed instead.
    fn pipe(state: &Arc<ProxyState>, generation: u64, client: TcpStream, server: TcpStream) {
        {
            // Checked under the lock a cut drains: either the cut sees this connection, or
            // this sees the cut.
            let mut open = state.open.lock().unwrap();
            if state.generation.load(Ordering::SeqCst) != generation {
                return;
            }
            open.extend([client.try_clone().unwrap(), server.try_clone().unwrap()]);
        }
        let copy = |mut from: TcpStream, mut to: TcpStream, capture: Option<Arc<ProxyState>>| {
            std::thread::spawn(move || {
                let mut buf = vec![0u8; 64 << 10];
                loop {
                    let n = match from.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => n,
                    };
                    if let Some(state) = &capture {
                        let mut c = state.captured.lock().unwrap();
                        let room = CAPTURE_LIMIT.saturating_sub(c.len()).min(n);
                        c.extend_from_slice(&buf[..room]);
                    }
                    if to.write_all(&buf[..n]).is_err() {
                        break;
                    }
                }
                let _ = to.shutdown(Shutdown::Write);
                let _ = from.shutdown(Shutdown::Read);
            });
        };
        copy(
            client.try_clone().unwrap(),
            server.try_clone().unwrap(),
            Some(state.clone()),
        );
        copy(server, client, None);
    }
}

impl Drop for TcpProxy {
    fn drop(&mut self) {
        self.state.stopped.store(true, Ordering::SeqCst);
        for s in self.state.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}
