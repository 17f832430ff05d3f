//! The learned policy behind a policy server (`pushgen-trainer serve-policy`), as a
//! [`Policy`] the closed-loop harness can drive: `pushgen-trainer eval --policy-endpoint`.
//!
//! Each push is one `Act` call, made from the harness's (rayon) thread by blocking on a tokio
//! runtime the caller owns. The request carries either the rendered image or, with
//! [`RemoteInput::PointCloud`], every pixel's return of the simulated sensor (table,
//! fingertip and cuboid) for the server to segment, which tests the server's whole pipeline.
//! A failed call is not a policy failure: the first one is kept in [`RemoteErrors`] and the
//! evaluation that saw it is refused as a whole.

use pushgen_proto::AuthChannel;
use pushgen_proto::policy_v1::push_policy_client::PushPolicyClient;
use pushgen_proto::policy_v1::{self as wire, act_request::Observation as WireObservation};
use pushgen_sim::evaluation::{EvalProtocol, EvalSummary, Randomisation, TrialWorlds, evaluate_in};
use pushgen_sim::point_cloud::{OpticalPose, optical_point_cloud};
use pushgen_sim::{
    CuboidParams, CuboidSize, DepthCamera, Observation, PhysicsParams, Policy, PolicyError,
    PolicyStep, PushWorld, Renderer, SceneState, SimError, Vec2,
};
use std::sync::{Arc, Mutex};
use tokio::runtime::Handle;

/// What a remote policy sends the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RemoteInput {
    /// The rendered 100 x 100 x 2 image.
    Image,
    /// The simulated sensor's whole point cloud (optical frame of the default camera) and the
    /// fingertip's position.
    PointCloud,
}

/// The first failed call of an evaluation, shared by its policies.
#[derive(Debug, Clone, Default)]
pub struct RemoteErrors(Arc<Mutex<Option<tonic::Status>>>);

impl RemoteErrors {
    fn record(&self, status: tonic::Status) {
        let mut first = self.0.lock().expect("not poisoned");
        if first.is_none() {
            *first = Some(status);
        }
    }

    /// The first failed call, if any.
    pub fn first(&self) -> Option<tonic::Status> {
        self.0.lock().expect("not poisoned").clone()
    }
}

/// A policy whose pushes come from a policy server.
pub struct RemotePolicy {
    client: PushPolicyClient<AuthChannel>,
    runtime: Handle,
    input: RemoteInput,
    sensor: Option<(Renderer, OpticalPose)>,
    errors: RemoteErrors,
}

impl RemotePolicy {
    /// A policy calling the server behind `client` on `runtime` (which must not be the
    /// runtime of the calling thread). With [`RemoteInput::PointCloud`] it renders the
    /// simulated sensor's cloud of `cuboid` itself.
    pub fn new(
        client: PushPolicyClient<AuthChannel>,
        runtime: Handle,
        input: RemoteInput,
        cuboid: CuboidParams,
        errors: RemoteErrors,
    ) -> Self {
        let sensor = (input == RemoteInput::PointCloud).then(|| {
            let camera = DepthCamera::default();
            let pose = OpticalPose::of_camera(&camera).expect("the default camera has a pose");
            (Renderer::new(camera, cuboid), pose)
        });
        Self {
            client,
            runtime,
            input,
            sensor,
            errors,
        }
    }
}

impl Policy for RemotePolicy {
    fn name(&self) -> &str {
        "learned"
    }

    fn needs_observation(&self) -> bool {
        self.input == RemoteInput::Image
    }

    fn act(
        &mut self,
        observation: Option<&Observation>,
        scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        let cannot = |reason: String| PolicyError::CannotAct {
            policy: "learned".into(),
            reason,
        };
        let observation = match (&mut self.sensor, observation) {
            (Some((renderer, pose)), _) => WireObservation::PointCloud(wire::PointCloud {
                xyz: optical_point_cloud(pose, renderer.cast_all(scene, None)),
                sensor: None,
            }),
            (None, Some(obs)) => WireObservation::Image(wire::Image {
                width: obs.width as u32,
                height: obs.height as u32,
                data: obs.data.clone(),
            }),
            (None, None) => return Err(cannot("no observation was rendered".into())),
        };
        let request = wire::ActRequest {
            observation: Some(observation),
            fingertip: Some(wire::Vec2 {
                x: scene.fingertip.x,
                y: scene.fingertip.y,
            }),
            return_image: false,
        };
        let mut client = self.client.clone();
        let answer = self
            .runtime
            .block_on(async move { client.act(request).await });
        match answer {
            Ok(r) => {
                let push = r.into_inner().push.unwrap_or_default();
                Ok(PolicyStep::push(Vec2::new(push.x, push.y)))
            }
            Err(status) => {
                let reason = format!("the policy server answered {status}");
                self.errors.record(status);
                Err(cannot(reason))
            }
        }
    }
}

/// Why an evaluation through a policy server could not run or cannot be trusted.
#[derive(Debug, thiserror::Error)]
pub enum RemoteEvalError {
    /// The cuboid or physics is invalid.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A call failed, so some trial's outcome is the network's, not the policy's.
    #[error("a call to the policy server failed, so the evaluation is void: {0}")]
    Call(tonic::Status),
}

/// The closed-loop evaluation of the policy behind `client` on `cuboid`: the same protocol
/// and trials as [`crate::policy::evaluate_checkpoint`], each push one `Act` call.
pub fn evaluate_remote(
    client: PushPolicyClient<AuthChannel>,
    runtime: Handle,
    input: RemoteInput,
    cuboid: CuboidParams,
    randomisation: &Randomisation,
    protocol: &EvalProtocol,
) -> Result<EvalSummary, RemoteEvalError> {
    let world = PushWorld::new(cuboid, PhysicsParams::default())?;
    let worlds = TrialWorlds::randomised(&world, DepthCamera::default(), *randomisation)?;
    let errors = RemoteErrors::default();
    let make = || {
        RemotePolicy::new(
            client.clone(),
            runtime.clone(),
            input,
            cuboid,
            errors.clone(),
        )
    };
    let summary = evaluate_in(&worlds, make, protocol);
    match errors.first() {
        Some(status) => Err(RemoteEvalError::Call(status)),
        None => Ok(summary),
    }
}

/// `n` requests of seeded 6 x 14 cm scenes (the cuboid near the table's centre at any
/// orientation, the fingertip 12 cm from it), as a robot would send them: the load of
/// `pushgen-trainer bench-policy`.
pub fn bench_requests(input: RemoteInput, n: usize) -> Vec<wire::ActRequest> {
    use rand::{Rng, SeedableRng};
    let size = CuboidSize::from_cm(6.0, 14.0).expect("a valid size");
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).expect("the default camera has a pose");
    let mut renderer = Renderer::new(camera, CuboidParams::new(size));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    (0..n)
        .map(|_| {
            let cuboid = pushgen_sim::Pose2::from_deg(
                rng.random_range(-0.05..0.05),
                rng.random_range(-0.05..0.05),
                rng.random_range(0.0..180.0),
            );
            let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let fingertip = Vec2::new(cuboid.x + 0.12 * a.cos(), cuboid.y + 0.12 * a.sin());
            let scene = SceneState { cuboid, fingertip };
            let observation = match input {
                RemoteInput::Image => {
                    let obs = renderer.observe(&scene, None);
                    WireObservation::Image(wire::Image {
                        width: obs.width as u32,
                        height: obs.height as u32,
                        data: obs.data,
                    })
                }
                RemoteInput::PointCloud => WireObservation::PointCloud(wire::PointCloud {
                    xyz: optical_point_cloud(&pose, renderer.cast_all(&scene, None)),
                    sensor: None,
                }),
            };
            wire::ActRequest {
                observation: Some(observation),
                fingertip: Some(wire::Vec2 {
                    x: fingertip.x,
                    y: fingertip.y,
                }),
                return_image: false,
            }
        })
        .collect()
}

/// One round of [`measure_load`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoadReport {
    /// Concurrent clients, each on its own connection.
    pub clients: usize,
    /// Seconds the round called for.
    pub seconds: f64,
    /// Calls answered.
    pub calls: usize,
    /// Calls answered per second, all clients together.
    pub calls_per_s: f64,
    /// Latency of one call as its client saw it, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Slowest, ms.
    pub max_ms: f64,
    /// Mean of the answers' batch sizes.
    pub mean_batch: f64,
}

/// `clients` concurrent clients calling `Act` back to back with `requests` (in turn) for
/// `duration` after one warm-up call each. Any failed call fails the round.
pub async fn measure_load(
    endpoint: &str,
    token: &str,
    tls: Option<pushgen_proto::ClientTls>,
    clients: usize,
    duration: std::time::Duration,
    requests: &[wire::ActRequest],
) -> Result<LoadReport, anyhow::Error> {
    use anyhow::Context;
    use std::time::Instant;
    let requests = Arc::new(requests.to_vec());
    let mut connected = Vec::with_capacity(clients);
    for _ in 0..clients {
        let channel = pushgen_proto::connect(endpoint, tls.clone())
            .await
            .with_context(|| format!("connecting to the policy server at {endpoint}"))?;
        let mut client = pushgen_proto::policy_client(channel, token)?;
        client
            .act(requests[0].clone())
            .await
            .context("the warm-up call failed")?;
        connected.push(client);
    }
    let started = Instant::now();
    let deadline = started + duration;
    let mut tasks = tokio::task::JoinSet::new();
    for (c, mut client) in connected.into_iter().enumerate() {
        let requests = requests.clone();
        tasks.spawn(async move {
            let (mut latencies, mut batches) = (Vec::new(), 0usize);
            let mut i = c;
            while Instant::now() < deadline {
                let t = Instant::now();
                let answer = client.act(requests[i % requests.len()].clone()).await?;
                latencies.push(t.elapsed().as_secs_f64() * 1e3);
                batches += answer.into_inner().batch_size as usize;
                i += 1;
            }
            Ok::<_, tonic::Status>((latencies, batches))
        });
    }
    let (mut latencies, mut batches) = (Vec::new(), 0usize);
    while let Some(done) = tasks.join_next().await {
        let (l, b) = done.context("a client task panicked")??;
        latencies.extend(l);
        batches += b;
    }
    let elapsed = started.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    let quantile = |q: f64| {
        latencies
            .get(((latencies.len() as f64 * q).ceil() as usize).saturating_sub(1))
            .copied()
            .unwrap_or(f64::NAN)
    };
    Ok(LoadReport {
        clients,
        seconds: elapsed,
        calls: latencies.len(),
        calls_per_s: latencies.len() as f64 / elapsed,
        p50_ms: quantile(0.5),
        p99_ms: quantile(0.99),
        max_ms: latencies.last().copied().unwrap_or(f64::NAN),
        mean_batch: batches as f64 / latencies.len().max(1) as f64,
    })
}
