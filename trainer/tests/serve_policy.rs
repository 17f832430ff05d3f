//! The policy server (`pushgen-trainer serve-policy`) with the shipped model: a real gRPC
//! server on loopback, called as a robot and the evaluation harness call it.
//!
//! - the token is required (health is not); a malformed request gets INVALID_ARGUMENT naming
//!   the field, and the server goes on answering;
//! - an image gets exactly the in-process policy's push; a point cloud gets the image the
//!   simulator renders and that image's push;
//! - concurrent calls share network calls and get the pushes they would get alone;
//! - `/metrics` counts calls by input and code; `Describe` names the checkpoint's bytes;
//! - a closed-loop evaluation through the server is the in-process evaluation, trial for
//!   trial;
//! - the binary and the Python client (grpcio) end to end.

mod common;

use pushgen_artifacts::sha256_hex;
use pushgen_proto::policy_v1::act_request::Observation as WireObservation;
use pushgen_proto::policy_v1::push_policy_client::PushPolicyClient;
use pushgen_proto::policy_v1::{self as wire};
use pushgen_proto::{AuthChannel, policy_client};
use pushgen_sim::evaluation::{EvalProtocol, Randomisation};
use pushgen_sim::point_cloud::{OpticalPose, Segmentation, optical_point_cloud};
use pushgen_sim::{
    CuboidParams, CuboidSize, DepthCamera, Observation, Policy, Pose2, Renderer, SceneState, Vec2,
};
use pushgen_trainer::policy::{evaluate_checkpoint, evaluate_checkpoint_in};
use pushgen_trainer::remote::{RemoteInput, bench_requests, evaluate_remote};
use pushgen_trainer::serve::{ServePolicyConfig, run};
use pushgen_trainer::{Checkpoint, LearnedPolicy};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use tonic::Code;

const TOKEN: &str = "p0licy-t0ken";

fn checkpoint_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/paper/checkpoint.json")
}

fn checkpoint() -> Checkpoint {
    // One intra-op thread everywhere, so the server's network and the in-process one compute
    // the same floats.
    tch::set_num_threads(1);
    Checkpoint::read(&checkpoint_path()).unwrap()
}

/// A server on its own runtime (so the test's blocking calls cannot stall it), its gRPC and
/// metrics addresses, stopped on drop.
struct Server {
    grpc: String,
    metrics: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
    runtime: tokio::runtime::Runtime,
}

impl Server {
    fn start(max_batch: usize) -> Self {
        let config = ServePolicyConfig {
            checkpoint: checkpoint(),
            token: TOKEN.into(),
            tls: None,
            device: tch::Device::Cpu,
            max_batch,
            camera: DepthCamera::default(),
            segmentation: Segmentation::SIMULATOR,
        };
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
                let metrics = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
                addr_tx
                    .send((grpc.local_addr().unwrap(), metrics.local_addr().unwrap()))
                    .unwrap();
                run(grpc, Some(metrics), config, async move {
                    let _ = stopped.await;
                })
                .await
                .unwrap();
            });
        });
        let (grpc, metrics) = addr_rx.recv().unwrap();
        Self {
            grpc: format!("http://{grpc}"),
            metrics: metrics.to_string(),
            stop: Some(stop),
            thread: Some(thread),
            runtime: tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap(),
        }
    }

    fn client(&self, token: &str) -> PushPolicyClient<AuthChannel> {
        let channel = self
            .runtime
            .block_on(pushgen_proto::connect(&self.grpc, None))
            .unwrap();
        policy_client(channel, token).unwrap()
    }

    fn act(&self, request: wire::ActRequest) -> Result<wire::ActResponse, tonic::Status> {
        let mut c = self.client(TOKEN);
        self.runtime
            .block_on(async move { c.act(request).await })
            .map(|r| r.into_inner())
    }

    fn scrape(&self) -> String {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(&self.metrics).unwrap();
        write!(
            s,
            "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut text = String::new();
        s.read_to_string(&mut text).unwrap();
        text
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.thread.take().unwrap().join().unwrap();
    }
}

fn scenes(size: CuboidSize, n: usize) -> Vec<SceneState> {
    (0..n)
        .map(|i| {
            let t = i as f64;
            let cuboid =
                Pose2::from_deg(0.01 * (t % 5.0) - 0.02, 0.03 - 0.01 * (t % 4.0), 17.0 * t);
            let a = 0.7 * t;
            // Clear of the cuboid whatever its orientation: beyond its half diagonal.
            let (w, l) = size.cm();
            let r = 0.005 * (w * w + l * l).sqrt() + 0.015 + 0.01 * (t % 7.0);
            SceneState {
                cuboid,
                fingertip: Vec2::new(cuboid.x + r * a.cos(), cuboid.y + r * a.sin()),
            }
        })
        .collect()
}

fn image_request(obs: &Observation) -> wire::ActRequest {
    wire::ActRequest {
        observation: Some(WireObservation::Image(wire::Image {
            width: obs.width as u32,
            height: obs.height as u32,
            data: obs.data.clone(),
        })),
        fingertip: None,
        return_image: false,
    }
}

fn cloud_request(xyz: Vec<f32>, fingertip: Vec2) -> wire::ActRequest {
    wire::ActRequest {
        observation: Some(WireObservation::PointCloud(wire::PointCloud {
            xyz,
            sensor: None,
        })),
        fingertip: Some(wire::Vec2 {
            x: fingertip.x,
            y: fingertip.y,
        }),
        return_image: true,
    }
}

fn in_process_push(policy: &mut LearnedPolicy, obs: &Observation, scene: &SceneState) -> Vec2 {
    policy.act(Some(obs), scene).unwrap().push
}

#[test]
fn every_call_needs_the_token_and_health_does_not() {
    let server = Server::start(8);
    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let scene = scenes(size, 1)[0];
    let obs = Renderer::new(DepthCamera::default(), CuboidParams::new(size)).observe(&scene, None);
    let mut wrong = server.client("not-the-token");
    // Every RPC of the protocol, from its descriptor, so that a new one without a case here
    // fails this test.
    use prost::Message;
    let fds =
        prost_types::FileDescriptorSet::decode(pushgen_proto::POLICY_FILE_DESCRIPTOR_SET).unwrap();
    let methods: Vec<String> = fds
        .file
        .iter()
        .flat_map(|f| &f.service)
        .flat_map(|s| s.method.iter().map(|m| m.name().to_string()))
        .collect();
    assert_eq!(methods, ["Act", "Describe"]);
    for method in &methods {
        let e = match method.as_str() {
            "Act" => server
                .runtime
                .block_on(wrong.act(image_request(&obs)))
                .unwrap_err(),
            "Describe" => server
                .runtime
                .block_on(wrong.describe(wire::DescribeRequest {}))
                .unwrap_err(),
            other => panic!("the policy RPC {other} has no case here: add one"),
        };
        assert_eq!(e.code(), Code::Unauthenticated, "{method}: {e}");
        assert!(e.message().contains("wrong bearer token"), "{method}: {e}");
    }
    // No token at all.
    let channel = server
        .runtime
        .block_on(pushgen_proto::connect(&server.grpc, None))
        .unwrap();
    let mut bare = wire::push_policy_client::PushPolicyClient::new(channel.clone());
    let e = server
        .runtime
        .block_on(bare.act(image_request(&obs)))
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e}");
    assert!(e.message().contains("missing bearer token"), "{e}");
    // Health answers without one.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = server
        .runtime
        .block_on(health.check(tonic_health::pb::HealthCheckRequest {
            service: "pushgen.policy.v1.PushPolicy".into(),
        }))
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // And the right token is answered.
    assert!(server.act(image_request(&obs)).is_ok());
}

#[test]
fn malformed_requests_get_invalid_argument_naming_the_field() {
    let server = Server::start(8);
    let good = Observation::empty(100, 100);
    let mut nan = good.clone();
    nan.data[17] = f32::NAN;
    let tip = Vec2::new(0.0, -0.1);
    let mut looking_down = cloud_request(vec![0.0, 0.0, 0.5], tip);
    if let Some(WireObservation::PointCloud(c)) = &mut looking_down.observation {
        c.sensor = Some(wire::SensorPose {
            eye: Some(wire::Vec3 {
                x: 0.0,
                y: 0.0,
                z: 1.0,
            }),
            target: Some(wire::Vec3::default()),
        });
    }
    let mut no_fingertip = cloud_request(vec![0.0, 0.0, 0.5], tip);
    no_fingertip.fingertip = None;
    let cases: Vec<(&str, wire::ActRequest, &str)> = vec![
        ("no observation", wire::ActRequest::default(), "observation"),
        (
            "a 99-pixel-wide image",
            wire::ActRequest {
                observation: Some(WireObservation::Image(wire::Image {
                    width: 99,
                    height: 100,
                    data: vec![0.0; 19_800],
                })),
                ..Default::default()
            },
            "100 x 100",
        ),
        (
            "an image one float short",
            wire::ActRequest {
                observation: Some(WireObservation::Image(wire::Image {
                    width: 100,
                    height: 100,
                    data: vec![0.0; 19_999],
                })),
                ..Default::default()
            },
            "image.data",
        ),
        ("a NaN pixel", image_request(&nan), "image.data[17]"),
        (
            "a cloud of 7 floats",
            cloud_request(vec![0.1; 7], tip),
            "whole number of points",
        ),
        (
            "a NaN point",
            cloud_request(vec![0.1, 0.2, 0.9, f32::NAN, 0.0, 1.0], tip),
            "point 1 is not finite",
        ),
        ("a cloud without the fingertip", no_fingertip, "fingertip"),
        (
            "a sensor looking straight down",
            looking_down,
            "straight up or down",
        ),
        (
            "more than 2^20 points",
            cloud_request(vec![0.5; 3 * ((1 << 20) + 1)], tip),
            "at most 1048576 points",
        ),
    ];
    for (what, request, names) in cases {
        let e = server.act(request).unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{what}: {e}");
        assert!(e.message().contains(names), "{what}: {e}");
    }
    // The server goes on answering, and counted what it refused.
    assert!(server.act(image_request(&good)).is_ok());
    let metrics = server.scrape();
    assert!(
        metrics
            .contains(r#"pushgen_policy_act_total{input="point_cloud",code="invalid_argument"} 5"#),
        "{metrics}"
    );
    assert!(
        metrics.contains(r#"pushgen_policy_act_total{input="image",code="invalid_argument"} 3"#),
        "{metrics}"
    );
    assert!(
        metrics.contains(r#"pushgen_policy_act_total{input="none",code="invalid_argument"} 1"#),
        "{metrics}"
    );
    assert!(
        metrics.contains(r#"pushgen_policy_act_total{input="image",code="ok"} 1"#),
        "{metrics}"
    );
}

#[test]
fn an_image_gets_the_in_process_push_and_a_point_cloud_the_rendered_image() {
    let server = Server::start(8);
    let ck = checkpoint();
    let mut policy = LearnedPolicy::from_checkpoint(&ck).unwrap();
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).unwrap();
    for (w, l) in [(6.0, 14.0), (8.0, 22.0), (5.0, 19.0)] {
        let size = CuboidSize::from_cm(w, l).unwrap();
        let mut renderer = Renderer::new(camera, CuboidParams::new(size));
        for scene in scenes(size, 6) {
            let obs = renderer.observe(&scene, None);
            let expected = in_process_push(&mut policy, &obs, &scene);
            let answer = server.act(image_request(&obs)).unwrap();
            let push = answer.push.unwrap();
            assert_eq!((push.x, push.y), (expected.x, expected.y), "{w}x{l}");
            assert_eq!(answer.cuboid_pixels as usize, obs.point_count());
            assert!(answer.cloud.is_none() && answer.image.is_none());

            let cloud = optical_point_cloud(&pose, renderer.cast_all(&scene, None));
            let answer = server.act(cloud_request(cloud, scene.fingertip)).unwrap();
            let image = answer.image.unwrap();
            assert_eq!((image.width, image.height), (100, 100));
            for (i, (a, b)) in obs.data.iter().zip(&image.data).enumerate() {
                assert_eq!(*a == 0.0, *b == 0.0, "{w}x{l}: pixel {i} set differently");
                assert!((a - b).abs() <= 1e-5, "{w}x{l}: pixel {i}: {a} vs {b}");
            }
            let counts = answer.cloud.unwrap();
            assert_eq!(counts.points, 10_000);
            assert_eq!(answer.cuboid_pixels as usize, obs.point_count());
            assert_eq!(
                counts.table + counts.fingertip + answer.cuboid_pixels,
                counts.points
            );
            let push = answer.push.unwrap();
            assert!(
                (push.x - expected.x).abs() < 1e-4 && (push.y - expected.y).abs() < 1e-4,
                "{w}x{l}: {push:?} vs {expected:?}"
            );
        }
    }
    let describe = server
        .runtime
        .block_on(server.client(TOKEN).describe(wire::DescribeRequest {}))
        .unwrap()
        .into_inner();
    assert_eq!(describe.step, ck.meta.step);
    let dir = checkpoint_path().parent().unwrap().to_path_buf();
    assert_eq!(
        describe.weights_sha256,
        sha256_hex(&std::fs::read(dir.join("checkpoint.safetensors")).unwrap())
    );
    assert_eq!(
        describe.meta_sha256,
        sha256_hex(&std::fs::read(dir.join("checkpoint.json")).unwrap())
    );
    let camera_back: DepthCamera = serde_json::from_str(&describe.camera_json).unwrap();
    assert_eq!(camera_back, camera);
}

#[test]
fn concurrent_calls_share_network_calls_and_get_their_own_pushes() {
    let server = Server::start(16);
    let requests = bench_requests(RemoteInput::Image, 48);
    let alone: Vec<wire::Vec2> = requests
        .iter()
        .map(|r| server.act(r.clone()).unwrap().push.unwrap())
        .collect();
    let client = server.client(TOKEN);
    let answers = server.runtime.block_on(async {
        let calls = requests.iter().cloned().map(|r| {
            let mut c = client.clone();
            tokio::spawn(async move { c.act(r).await.map(|a| a.into_inner()) })
        });
        let mut answers = Vec::new();
        for call in calls.collect::<Vec<_>>() {
            answers.push(call.await.unwrap().unwrap());
        }
        answers
    });
    let mut shared = 0;
    for (answer, alone) in answers.iter().zip(&alone) {
        let push = answer.push.unwrap();
        // A batch may sum in another order than a lone image: the same push to float
        // rounding, and never another request's push (those differ by centimetres).
        assert!(
            (push.x - alone.x).abs() < 1e-5 && (push.y - alone.y).abs() < 1e-5,
            "{push:?} vs {alone:?}"
        );
        assert!((1..=16).contains(&answer.batch_size));
        shared += (answer.batch_size > 1) as usize;
    }
    assert!(shared > 0, "48 calls at once ran one by one");
    let metrics = server.scrape();
    assert!(
        metrics.contains("pushgen_policy_batch_size_count"),
        "{metrics}"
    );
    assert!(
        metrics.contains("pushgen_policy_checkpoint_step"),
        "{metrics}"
    );
}

#[test]
fn an_evaluation_through_the_server_is_the_in_process_evaluation() {
    let server = Server::start(1);
    let ck = checkpoint();
    let size = CuboidSize::from_cm(7.0, 13.0).unwrap();
    let protocol = EvalProtocol {
        trials: 12,
        seed: 5,
        ..EvalProtocol::default()
    };
    let local = evaluate_checkpoint(&ck, CuboidParams::new(size), &protocol).unwrap();
    let remote = evaluate_remote(
        server.client(TOKEN),
        server.runtime.handle().clone(),
        RemoteInput::Image,
        CuboidParams::new(size),
        &Randomisation::NONE,
        &protocol,
    )
    .unwrap();
    assert_eq!(remote.to_json(), local.to_json());
    assert!(local.successes > 0);

    // With each trial's physics drawn from ranges, the two still run the same trials.
    let randomised = Randomisation {
        table_friction: [0.5, 1.5],
        mass: [0.5, 2.0],
        centre_of_mass_shift: 0.5,
        ..Randomisation::NONE
    };
    let local_randomised = evaluate_checkpoint_in(
        &ck,
        CuboidParams::new(size),
        &DepthCamera::default(),
        &randomised,
        &protocol,
    )
    .unwrap();
    let remote_randomised = evaluate_remote(
        server.client(TOKEN),
        server.runtime.handle().clone(),
        RemoteInput::Image,
        CuboidParams::new(size),
        &randomised,
        &protocol,
    )
    .unwrap();
    assert_eq!(remote_randomised.to_json(), local_randomised.to_json());
    assert_ne!(local_randomised.to_json(), local.to_json());

    // A server that refuses the calls voids the evaluation instead of scoring failures.
    let e = evaluate_remote(
        server.client("wrong"),
        server.runtime.handle().clone(),
        RemoteInput::Image,
        CuboidParams::new(size),
        &Randomisation::NONE,
        &EvalProtocol {
            trials: 2,
            ..protocol
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("evaluation is void"), "{e}");
}

/// `pushgen-trainer serve-policy` as a process, with a token file, called by the Python
/// client with a point cloud that `pushgen render` would write.
#[test]
fn the_binary_serves_the_python_client_a_push_for_a_point_cloud() {
    if !common::python_can_import(
        "grpc_tools.protoc",
        "the_binary_serves_the_python_client",
        "run scripts/setup-python.sh",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, format!("{TOKEN}\n")).unwrap();
    let mut server = Command::new(env!("CARGO_BIN_EXE_pushgen-trainer"))
        .args([
            "--threads",
            "1",
            "--device",
            "cpu",
            "serve-policy",
            "--listen",
            "127.0.0.1:0",
        ])
        .arg("--checkpoint")
        .arg(checkpoint_path())
        .arg("--token-file")
        .arg(&token)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut line = String::new();
    BufReader::new(server.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let server = Kill(server);
    let bound: serde_json::Value = serde_json::from_str(&line).unwrap();
    let grpc = bound["grpc"].as_str().unwrap().to_string();

    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let scene = scenes(size, 3)[2];
    let camera = DepthCamera::default();
    let mut renderer = Renderer::new(camera, CuboidParams::new(size));
    let pose = OpticalPose::of_camera(&camera).unwrap();
    let cloud = optical_point_cloud(&pose, renderer.cast_all(&scene, None));
    let file = dir.path().join("point_cloud.f32");
    let bytes: Vec<u8> = cloud.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&file, bytes).unwrap();

    let client = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/act_client.py");
    let out = Command::new(common::python())
        .arg(&client)
        .args(["--endpoint", &grpc])
        .arg("--token-file")
        .arg(&token)
        .arg("--cloud")
        .arg(&file)
        // `--fingertip=X,Y`: a negative X must not read as an option.
        .arg(format!(
            "--fingertip={},{}",
            scene.fingertip.x, scene.fingertip.y
        ))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let obs = renderer.observe(&scene, None);
    let mut policy = LearnedPolicy::from_checkpoint(&checkpoint()).unwrap();
    let expected = in_process_push(&mut policy, &obs, &scene);
    let push = printed["push"].as_array().unwrap();
    assert!(
        (push[0].as_f64().unwrap() - expected.x).abs() < 1e-4
            && (push[1].as_f64().unwrap() - expected.y).abs() < 1e-4,
        "{printed} vs {expected:?}"
    );
    assert_eq!(printed["cuboid_pixels"], obs.point_count());
    assert_eq!(printed["points"], 10_000);

    // The Python client with the wrong token says so and fails.
    let wrong = dir.path().join("wrong");
    std::fs::write(&wrong, "nope").unwrap();
    let out = Command::new(common::python())
        .arg(&client)
        .args(["--endpoint", &grpc])
        .arg("--token-file")
        .arg(&wrong)
        .arg("--cloud")
        .arg(&file)
        .args(["--fingertip", "0,0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("UNAUTHENTICATED"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    drop(server);
}
