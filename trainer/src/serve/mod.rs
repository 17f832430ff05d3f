//! `pushgen-trainer serve-policy`: the learned policy as a gRPC service (`pushgen.policy.v1`,
//! `proto/pushgen/policy/v1/policy.proto`) that a robot or the evaluation harness calls.
//!
//! - `Act` takes the 100 x 100 x 2 image, or a sensor's raw point cloud plus the fingertip's
//!   position, which [`pushgen_sim::point_cloud::CloudImager`] turns into the image exactly as
//!   the simulator's pipeline does (on tokio's blocking pool); the [`batcher`] runs the network
//!   on every request waiting and answers each with its push.
//! - Every RPC passes the same bearer-token interceptor as the coordinator's
//!   ([`pushgen_proto::Auth`]), over optional TLS ([`pushgen_proto::TlsFiles`]); the standard
//!   health service needs no token.
//! - [`metrics`]: `/metrics` on its own HTTP port.
//!
//! A request is checked field by field before any work is done, and a bad one gets
//! `INVALID_ARGUMENT` naming the field; a full queue gets `RESOURCE_EXHAUSTED`.

pub mod batcher;
pub mod metrics;

use crate::checkpoint::Checkpoint;
use crate::model::IMAGE_LEN;
use batcher::{Batcher, InferError};
use metrics::PolicyMetrics;
use pushgen_artifacts::sha256_hex;
use pushgen_proto::policy_v1::push_policy_server::{PushPolicy, PushPolicyServer};
use pushgen_proto::policy_v1::{self as wire, act_request::Observation as WireObservation};
use pushgen_proto::{Auth, TlsFiles};
use pushgen_sim::point_cloud::{
    CloudCounts, CloudImager, MAX_CLOUD_POINTS, OpticalPose, PointCloudError, Segmentation,
};
use pushgen_sim::{DepthCamera, Observation, Vec2};
use std::future::Future;
use std::sync::Arc;
use std::time::Instant;
use tch::Device;
use tokio::net::TcpListener;
use tonic::transport::Server;
use tonic::{Request, Response, Status};

/// The largest request the server decodes: a cloud of [`MAX_CLOUD_POINTS`] points and change.
pub const MAX_ACT_REQUEST_BYTES: usize = 3 * 4 * MAX_CLOUD_POINTS + 1024 * 1024;

/// The largest image value accepted, m: an image holds positions relative to the fingertip,
/// and nothing a camera sees of a table is 10 m from it.
pub const MAX_IMAGE_VALUE: f32 = 10.0;

/// What the policy server runs with.
#[derive(Clone)]
pub struct ServePolicyConfig {
    /// The served checkpoint.
    pub checkpoint: Checkpoint,
    /// The bearer token every RPC must carry.
    pub token: String,
    /// TLS identity; `None` serves plain HTTP/2.
    pub tls: Option<TlsFiles>,
    /// Where the network runs.
    pub device: Device,
    /// Most requests one network call runs.
    pub max_batch: usize,
    /// The camera the policy was trained with: the images' geometry, and the sensor pose a
    /// point cloud without one is taken to have.
    pub camera: DepthCamera,
    /// How point clouds are segmented.
    pub segmentation: Segmentation,
}

/// Errors starting or running the policy server.
#[derive(Debug, thiserror::Error)]
pub enum ServePolicyError {
    /// The configuration is not usable.
    #[error("invalid policy server configuration: {0}")]
    Config(String),
    /// The checkpoint gives no network.
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    /// The gRPC transport failed.
    #[error("gRPC server failed: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The metrics server failed.
    #[error("metrics server failed: {0}")]
    Io(#[from] std::io::Error),
}

struct PolicyService {
    batcher: Batcher,
    metrics: Arc<PolicyMetrics>,
    camera: DepthCamera,
    default_sensor: OpticalPose,
    segmentation: Segmentation,
    describe: wire::DescribeResponse,
}

/// Serves the policy on `grpc` (and `/metrics` on `metrics`, if given) until `shutdown`
/// resolves. The caller binds the listeners, so tests can use port 0.
pub async fn run<F>(
    grpc: TcpListener,
    metrics: Option<TcpListener>,
    config: ServePolicyConfig,
    shutdown: F,
) -> Result<(), ServePolicyError>
where
    F: Future<Output = ()> + Send + 'static,
{
    if config.token.trim().is_empty() {
        return Err(ServePolicyError::Config(
            "the bearer token is empty: give a token file with a non-empty token".into(),
        ));
    }
    if !(1..=1024).contains(&config.max_batch) {
        return Err(ServePolicyError::Config(format!(
            "the batch limit must be 1 to 1024 requests, not {}",
            config.max_batch
        )));
    }
    let imager = CloudImager::new(config.camera, config.segmentation)
        .map_err(|e| ServePolicyError::Config(e.to_string()))?;
    if (config.camera.width, config.camera.height) != (100, 100) {
        return Err(ServePolicyError::Config(
            "the policy's images are 100 x 100 pixels".into(),
        ));
    }
    let ck = &config.checkpoint;
    let metrics_state = Arc::new(PolicyMetrics::new(ck.meta.step));
    let observer = {
        let m = metrics_state.clone();
        Box::new(move |n, elapsed| m.batch(n, elapsed))
    };
    let batcher = Batcher::start(ck, config.device, config.max_batch, observer)?;
    let describe = wire::DescribeResponse {
        step: ck.meta.step,
        architecture_json: serde_json::to_string(&ck.meta.architecture)
            .expect("an architecture serialises"),
        weights_sha256: ck.meta.weights_sha256.clone(),
        meta_sha256: sha256_hex(&ck.meta_json()),
        camera_json: serde_json::to_string(&config.camera).expect("a camera serialises"),
        table_margin_m: config.segmentation.table_margin,
        fingertip_margin_m: config.segmentation.fingertip_margin,
        max_batch: config.max_batch as u32,
    };
    let service = PolicyService {
        batcher,
        metrics: metrics_state.clone(),
        camera: config.camera,
        default_sensor: *imager.camera_pose(),
        segmentation: config.segmentation,
        describe,
    };

    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let metrics_task = metrics.map(|listener| {
        let app = metrics::router(metrics_state);
        let mut stop = stop_rx.clone();
        tokio::spawn(async move {
            axum::serve(listener, app)
                .with_graceful_shutdown(async move {
                    let _ = stop.wait_for(|s| *s).await;
                })
                .await
        })
    });

    let (health, health_service) = tonic_health::server::health_reporter();
    for name in ["pushgen.policy.v1.PushPolicy", ""] {
        health
            .set_service_status(name, tonic_health::ServingStatus::Serving)
            .await;
    }
    let policy = PushPolicyServer::new(service)
        .max_decoding_message_size(MAX_ACT_REQUEST_BYTES)
        .max_encoding_message_size(MAX_ACT_REQUEST_BYTES);
    let mut builder = Server::builder().tcp_nodelay(true);
    if let Some(tls) = &config.tls {
        builder = builder.tls_config(tls.server_config())?;
    }
    let result = builder
        .add_service(health_service)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            policy,
            Auth::new(&config.token),
        ))
        .serve_with_incoming_shutdown(
            tonic::transport::server::TcpIncoming::from(grpc).with_nodelay(Some(true)),
            async move {
                shutdown.await;
                let _ = stop_tx.send(true);
            },
        )
        .await;
    // The inference thread is not joined: it ends by itself, after its batch, once the last
    // handle of the batcher is gone with the service's last connection.
    if let Some(task) = metrics_task {
        match task.await {
            Ok(r) => r?,
            Err(e) => tracing::warn!(error = %e, "the metrics server task ended abnormally"),
        }
    }
    result?;
    Ok(())
}

#[tonic::async_trait]
impl PushPolicy for PolicyService {
    async fn act(
        &self,
        request: Request<wire::ActRequest>,
    ) -> Result<Response<wire::ActResponse>, Status> {
        let started = Instant::now();
        let request = request.into_inner();
        let input = match &request.observation {
            Some(WireObservation::Image(_)) => "image",
            Some(WireObservation::PointCloud(_)) => "point_cloud",
            None => "none",
        };
        let answer = self.answer(request).await;
        let code = answer
            .as_ref()
            .map_or_else(|s| s.code(), |_| tonic::Code::Ok);
        self.metrics.act(input, code, started.elapsed());
        answer.map(Response::new)
    }

    async fn describe(
        &self,
        _request: Request<wire::DescribeRequest>,
    ) -> Result<Response<wire::DescribeResponse>, Status> {
        Ok(Response::new(self.describe.clone()))
    }
}

impl PolicyService {
    async fn answer(&self, request: wire::ActRequest) -> Result<wire::ActResponse, Status> {
        let (observation, counts) = match request.observation {
            None => {
                return Err(Status::invalid_argument(
                    "observation: an ActRequest needs an image or a point_cloud",
                ));
            }
            Some(WireObservation::Image(image)) => {
                (observation_of_image(&image, &self.camera)?, None)
            }
            Some(WireObservation::PointCloud(cloud)) => {
                let fingertip = request.fingertip.ok_or_else(|| {
                    Status::invalid_argument(
                        "fingertip: a point cloud needs the fingertip's position on the table",
                    )
                })?;
                let sensor = match &cloud.sensor {
                    None => self.default_sensor,
                    Some(pose) => sensor_pose(pose)?,
                };
                let fingertip = Vec2::new(fingertip.x, fingertip.y);
                let (camera, segmentation) = (self.camera, self.segmentation);
                let built = tokio::task::spawn_blocking(move || {
                    CloudImager::new(camera, segmentation)?.image(&cloud.xyz, &sensor, fingertip)
                })
                .await
                .map_err(|e| Status::internal(format!("building the image: {e}")))?;
                let (observation, counts) = built.map_err(|e| cloud_status(&e))?;
                (observation, Some(counts))
            }
        };
        let cuboid_pixels = observation.point_count() as u32;
        let image = request.return_image.then(|| wire::Image {
            width: observation.width as u32,
            height: observation.height as u32,
            data: observation.data.clone(),
        });
        let inference = self
            .batcher
            .infer(observation.data)
            .await
            .map_err(|e| match e {
                InferError::Overloaded => Status::resource_exhausted(e.to_string()),
                InferError::Stopped => Status::unavailable(e.to_string()),
                InferError::Network(_) => Status::internal(e.to_string()),
            })?;
        let [x, y] = inference.push;
        if !(x.is_finite() && y.is_finite()) {
            return Err(Status::internal(format!(
                "the network's push ({x}, {y}) is not finite"
            )));
        }
        Ok(wire::ActResponse {
            push: Some(wire::Vec2 {
                x: x as f64,
                y: y as f64,
            }),
            cuboid_pixels,
            batch_size: inference.batch_size as u32,
            image,
            cloud: counts.map(wire_counts),
        })
    }
}

/// An image from the wire, checked: the camera's size, every value finite and within
/// [`MAX_IMAGE_VALUE`].
fn observation_of_image(image: &wire::Image, camera: &DepthCamera) -> Result<Observation, Status> {
    let (w, h) = (camera.width, camera.height);
    if (image.width as usize, image.height as usize) != (w, h) {
        return Err(Status::invalid_argument(format!(
            "image: the policy sees {w} x {h} pixels, not {} x {}",
            image.width, image.height
        )));
    }
    if image.data.len() != IMAGE_LEN {
        return Err(Status::invalid_argument(format!(
            "image.data: 2 channels x {h} x {w} = {IMAGE_LEN} floats, not {}",
            image.data.len()
        )));
    }
    if let Some(i) = image
        .data
        .iter()
        .position(|v| !(v.is_finite() && v.abs() <= MAX_IMAGE_VALUE))
    {
        return Err(Status::invalid_argument(format!(
            "image.data[{i}] = {}: every value must be finite and at most {MAX_IMAGE_VALUE} m",
            image.data[i]
        )));
    }
    Ok(Observation {
        width: w,
        height: h,
        data: image.data.clone(),
    })
}

fn sensor_pose(pose: &wire::SensorPose) -> Result<OpticalPose, Status> {
    let point = |name: &str, v: &Option<wire::Vec3>| {
        v.as_ref().map(|v| [v.x, v.y, v.z]).ok_or_else(|| {
            Status::invalid_argument(format!("point_cloud.sensor.{name} is missing"))
        })
    };
    OpticalPose::look_at(point("eye", &pose.eye)?, point("target", &pose.target)?)
        .map_err(|e| cloud_status(&e))
}

fn cloud_status(e: &PointCloudError) -> Status {
    Status::invalid_argument(format!("point_cloud: {e}"))
}

fn wire_counts(c: CloudCounts) -> wire::CloudCounts {
    wire::CloudCounts {
        points: c.points as u32,
        outside_image: c.outside_image as u32,
        occluded: c.occluded as u32,
        table: c.table as u32,
        fingertip: c.fingertip as u32,
    }
}
