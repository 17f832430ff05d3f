//! The `checkpoint` fuzz target (see the `pushgen-fuzz` crate): a checkpoint's metadata JSON
//! and weights safetensors, read by `Checkpoint::from_parts` and then turned into tensors, the
//! model and Adam's state, as resuming a run does. It lives here, not in `pushgen-fuzz`,
//! because only the trainer links libtorch.
//!
//! An input is `[u32 LE length of the JSON][JSON][weights]`. Its fixup rewrites both headers'
//! lengths and the JSON's `weights_sha256` to the weights' actual sha256 (else nearly every
//! mutation would stop at the checksum).
//!
//! `cargo run -p pushgen-trainer --example fuzz_checkpoint -- run` (the same command line as
//! `pushgen-fuzz`).

use pushgen_artifacts::sha256_hex;
use pushgen_fuzz::Target;
use pushgen_fuzz::fixup::{join_two, resync_json_length, split_two, with_string_field};
use pushgen_trainer::adam::{Adam, AdamConfig};
use pushgen_trainer::arch::{ArchConfig, Architecture, Layer};
use pushgen_trainer::checkpoint::{Checkpoint, CheckpointMeta, DatasetInfo, TrainSettings};
use pushgen_trainer::data::DataConfig;
use pushgen_trainer::model::{Normalisation, PushNet};
use tch::Device;

fn main() -> std::process::ExitCode {
    pushgen_fuzz::main(&[Target {
        name: "checkpoint",
        about: "checkpoint JSON + safetensors -> Checkpoint::from_parts, tensors, model, Adam",
        run,
        fixup,
        dictionary: TOKENS,
        seeds,
        self_check: false,
    }])
}

const TOKENS: &[&str] = &[
    "\"type\":\"conv2d\"",
    "\"type\":\"linear\"",
    "\"type\":\"flatten\"",
    "\"type\":\"avg_pool2d\"",
    "\"type\":\"relu\"",
    "\"in_channels\":",
    "\"kernel_size\":",
    "\"padding\":",
    "\"stride\":",
    "\"in_features\":",
    "\"out_features\":",
    "\"dtype\":\"F32\"",
    "\"dtype\":\"F64\"",
    "\"shape\":[0,9223372036854775808]",
    "\"shape\":[1000000000000]",
    "\"data_offsets\":",
    "9223372036854775807",
    "-9223372036854775808",
    "1e308",
    "null",
    "\"adam.exp_avg.",
    "\"adam.exp_avg_sq.",
    ",",
    ":",
    "{",
    "}",
];

fn run(input: &[u8]) -> Result<(), String> {
    let (meta, weights) = split_two(input);
    let ck = Checkpoint::from_parts(meta, weights.to_vec(), "fuzz").map_err(|e| e.to_string())?;
    let tensors = ck.tensors().map_err(|e| e.to_string())?;
    let net = ck.model(Device::Cpu).map_err(|e| e.to_string())?;
    assert!(tensors.len() >= net.parameters().len());
    ck.model_and_optimiser(Device::Cpu, AdamConfig::default())
        .map_err(|e| e.to_string())?;
    Ok(())
}

fn fixup(input: &mut Vec<u8>) {
    resync_json_length(input, 0, 4);
    let (meta, weights) = split_two(input);
    let mut weights = weights.to_vec();
    resync_json_length(&mut weights, 0, 8);
    let meta = with_string_field(meta, "weights_sha256", &sha256_hex(&weights));
    *input = join_two(&meta, &weights);
}

fn meta() -> CheckpointMeta {
    let training = TrainSettings {
        adam: AdamConfig::default(),
        data: DataConfig::default(),
        total_steps: 10,
        lr_schedule: pushgen_proto::LrSchedule::Constant,
        checkpoint_every: 5,
        validate_every: 5,
        init_seed: 3,
        first_step: 0,
    };
    let dataset = DatasetInfo {
        manifest_sha256: "0".repeat(64),
        shards: 1,
        train_records: 9,
        validation_records: 1,
        train_sequences: 3,
        validation_sequences: 1,
    };
    CheckpointMeta::new(training, dataset)
}

/// Checkpoints of two tiny architectures (one pooled linear layer; one small convolution),
/// with and without Adam's moments, written by `Checkpoint::capture`.
fn seeds() -> Vec<(String, Vec<u8>)> {
    let linear = |name: &str, inputs: i64| Layer::Linear {
        in_features: inputs,
        out_features: 2,
        weight: format!("{name}.weight"),
        bias: format!("{name}.bias"),
    };
    let pooled = Architecture {
        layers: vec![
            Layer::AvgPool2d {
                kernel_size: 100,
                stride: 100,
            },
            Layer::Flatten,
            linear("fc", 2),
        ],
    };
    let conv = Architecture {
        layers: vec![
            Layer::Conv2d {
                in_channels: 2,
                out_channels: 1,
                kernel_size: 3,
                stride: 1,
                padding: 1,
                weight: "conv.weight".into(),
                bias: "conv.bias".into(),
            },
            Layer::Relu,
            Layer::AvgPool2d {
                kernel_size: 50,
                stride: 50,
            },
            Layer::Flatten,
            linear("fc", 4),
        ],
    };
    assert!(
        ArchConfig::default().build().is_ok(),
        "the paper's CNN builds"
    );
    let mut out = Vec::new();
    for (name, arch) in [("pooled", pooled), ("conv", conv)] {
        let net = PushNet::new(&arch, Normalisation::IDENTITY, Device::Cpu, 5).unwrap();
        let adam = Adam::new(AdamConfig::default(), net.parameters());
        for (suffix, optimiser) in [("", None), ("-adam", Some(&adam))] {
            let mut m = meta();
            m.step = 5;
            let ck = Checkpoint::capture(&net, optimiser, m).unwrap();
            let file = format!("{name}{suffix}.ckpt");
            out.push((file, join_two(&ck.meta_json(), &ck.weights)));
        }
    }
    out
}
