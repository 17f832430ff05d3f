//! The targets of the `pushgen-fuzz` binary: the campaign spec as TOML (what `pushgen submit
//! --spec` reads) and as the wire message (what SubmitCampaign decodes), the shard reader, and
//! the transition-table and expert file readers. Each runs the reader and, for what it
//! accepts, checks that it writes back to the same value and can be used without a panic.
//! Their seeds come from the project's own writers plus a few hand-made edge cases.

use prost::Message;
use pushgen_artifacts::{ShardReader, ShardRecord, ShardWriter, SparseImage};
use pushgen_fuzz::Target;
use pushgen_fuzz::fixup::{reseal_sha256_trailer, resync_json_length};
use pushgen_proto::{CampaignSpec, v1};
use pushgen_sim::geometry::{CuboidSize, Pose2, Vec2};
use pushgen_sim::mdp::{
    ExpertPolicy, Solution, SolveParams, StateSpace, TransitionParams, TransitionTable,
    estimate_transitions, value_iteration,
};
use pushgen_sim::world::{CuboidParams, PhysicsParams, SceneState};
use std::sync::Arc;

/// Every target of the binary.
pub fn all() -> Vec<Target> {
    vec![
        Target {
            name: "spec",
            about: "campaign spec TOML -> CampaignSpec::from_toml (validation included)",
            run: spec_toml,
            fixup: pushgen_fuzz::no_fixup,
            dictionary: SPEC_TOKENS,
            seeds: spec_seeds,
            self_check: false,
        },
        Target {
            name: "spec-wire",
            about: "v1::CampaignSpec protobuf -> CampaignSpec::from_proto (SubmitCampaign)",
            run: spec_wire,
            fixup: pushgen_fuzz::no_fixup,
            dictionary: &[],
            seeds: spec_wire_seeds,
            self_check: false,
        },
        Target {
            name: "shard",
            about: "shard safetensors -> ShardReader::parse",
            run: shard,
            fixup: |input| resync_json_length(input, 0, 8),
            dictionary: SAFETENSORS_TOKENS,
            seeds: shard_seeds,
            self_check: false,
        },
        Target {
            name: "transitions",
            about: "transitions.bin -> TransitionTable::from_bytes",
            run: transitions,
            fixup: mdp_fixup,
            dictionary: MDP_TOKENS,
            seeds: transitions_seeds,
            self_check: false,
        },
        Target {
            name: "expert",
            about: "expert.bin -> Solution::from_bytes, then the expert policy's lookup",
            run: expert,
            fixup: mdp_fixup,
            dictionary: MDP_TOKENS,
            seeds: expert_seeds,
            self_check: false,
        },
        // The engine's own checks (fuzz/tests/engine.rs): a planted panic, and a planted
        // allocation far over the budget, which aborts the process.
        Target {
            name: "self-panic",
            about: "engine check: panics on an input holding '!'",
            run: |input| {
                assert!(!input.contains(&b'!'), "planted panic");
                Ok(())
            },
            fixup: pushgen_fuzz::no_fixup,
            dictionary: &["!"],
            seeds: Vec::new,
            self_check: true,
        },
        Target {
            name: "self-abort",
            about: "engine check: allocates 1 TiB on an input holding '!'",
            run: |input| {
                if input.contains(&b'!') {
                    let huge: Vec<u8> = Vec::with_capacity(1 << 40);
                    std::hint::black_box(&huge);
                }
                Ok(())
            },
            fixup: pushgen_fuzz::no_fixup,
            dictionary: &["!"],
            seeds: Vec::new,
            self_check: true,
        },
    ]
}

const SPEC_TOKENS: &[&str] = &[
    "[mdp]\n",
    "[rollouts]\n",
    "[eval]\n",
    "[train]\n",
    "[rollouts.randomise]\n",
    "[dagger]\n",
    "rounds = ",
    "extra_sizes = ",
    "cost = ",
    "\"per-travel\"",
    "sensor_noise = ",
    "table_friction = ",
    "fingertip_friction = ",
    "[0.7, 1.3]",
    "[[mdp]]\n",
    "resolution_m = ",
    "bound_m = ",
    "ori_bins = ",
    "samples_per_state_action = ",
    "states_per_job = ",
    "sequences_per_size = ",
    "sequences_per_job = ",
    "trials_per_size = ",
    "push_budget = ",
    "steps = ",
    "checkpoint_every = ",
    "validation_fraction = ",
    "threads = ",
    "lr_schedule = ",
    "head = ",
    "\"classification\"",
    "training_sizes = ",
    "novel_sizes = ",
    "\"6x14\"",
    "\"30x30\"",
    "\"3x3\"",
    "\"1e308x5\"",
    "\"nanx6\"",
    "\"6.005x14\"",
    "name = ",
    "\"\\u0000\"",
    "\"\"\"",
    "'''",
    "[",
    "]",
    "{",
    "}",
    "=",
    ",",
    "\n",
    "nan",
    "inf",
    "-inf",
    "1e308",
    "2000",
    "0.002",
    "1.0",
];

const SAFETENSORS_TOKENS: &[&str] = &[
    "\"dtype\":",
    "\"shape\":",
    "\"data_offsets\":",
    "\"__metadata__\":",
    "\"F32\"",
    "\"I64\"",
    "\"F64\"",
    "\"U8\"",
    "\"BF16\"",
    "\"BOOL\"",
    "[1000000000000,2,100,100]",
    "[0,18446744073709551615]",
    "[18446744073709551615,1]",
    "[]",
    "\"sequence_ids\"",
    "\"observations\"",
    "\"format\":\"pushgen-shard\"",
    "\"version\":\"1\"",
    "\"size_cm\":\"6x14\"",
    "\"sequence_begin\":\"0\"",
    "\"sequence_end\":\"18446744073709551615\"",
    ",",
    ":",
    "{",
    "}",
    "\"",
];

const MDP_TOKENS: &[&str] = &[
    "\"lens\":",
    "\"states\":",
    "\"start\":",
    "\"end\":",
    "\"space\":",
    "\"cell\":",
    "\"ori_bins\":",
    "\"x_min\":",
    "\"x_max\":",
    "\"samples\":",
    "\"solve\":",
    "\"sweeps\":",
    "null",
    "[1000000000000,1]",
    "[18446744073709551615]",
    "{\"start\":0,\"end\":18446744073709551615}",
    "1e-300",
    "-1e300",
    "1e308",
    "\"per-travel\"",
    ",",
    ":",
    "{",
    "}",
];

fn spec_toml(input: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(input).map_err(|e| format!("not UTF-8: {e}"))?;
    let spec = CampaignSpec::from_toml(text).map_err(|e| e.to_string())?;
    check_spec(&spec);
    Ok(())
}

fn spec_wire(input: &[u8]) -> Result<(), String> {
    let wire = v1::CampaignSpec::decode(input).map_err(|e| e.to_string())?;
    let spec = CampaignSpec::from_proto(&wire).map_err(|e| e.to_string())?;
    check_spec(&spec);
    Ok(())
}

/// What an accepted spec must do: write back to itself in both forms, and have a job count
/// within the limit that validation enforced.
fn check_spec(spec: &CampaignSpec) {
    let toml = spec.to_toml();
    let back = CampaignSpec::from_toml(&toml)
        .unwrap_or_else(|e| panic!("an accepted spec does not read back: {e}\n{toml}"));
    assert_eq!(&back, spec, "TOML round trip");
    let wire = CampaignSpec::from_proto(&spec.to_proto())
        .unwrap_or_else(|e| panic!("an accepted spec does not read back from the wire: {e}"));
    assert_eq!(&wire, spec, "wire round trip");
    assert!(spec.job_count() <= pushgen_proto::spec::MAX_JOBS);
    assert!(!spec.evaluations().is_empty());
}

fn spec_seeds() -> Vec<(String, Vec<u8>)> {
    let mut seeds: Vec<(String, Vec<u8>)> = seed_specs()
        .into_iter()
        .map(|(name, spec)| (format!("{name}.toml"), spec.to_toml().into_bytes()))
        .collect();
    let minimal = "name = \"m\"\nseed = 3\ntraining_sizes = [\"14x6\"]\n";
    seeds.push(("minimal.toml".into(), minimal.into()));
    // Hand-made: inline tables, every section empty, deep nesting, a long name.
    let edge = format!(
        "name = \"{}\"\nseed = 18446744073709551615\ntraining_sizes = [\"6x14\", \"30x3\"]\n\
         mdp = {{ resolution_m = 0.05, bound_m = 1.0 }}\n[rollouts]\n[eval]\n[train]\n",
        "n".repeat(128)
    );
    seeds.push(("edge-inline.toml".into(), edge.into()));
    let nested = format!("name = {}1{}\n", "[".repeat(200), "]".repeat(200));
    seeds.push(("edge-nested.toml".into(), nested.into()));
    seeds
}

fn spec_wire_seeds() -> Vec<(String, Vec<u8>)> {
    seed_specs()
        .into_iter()
        .map(|(name, spec)| (format!("{name}.pb"), spec.to_proto().encode_to_vec()))
        .collect()
}

/// The presets, a data-only one, and the spec that used to cost 10 s and 5.6 GB to refuse.
fn seed_specs() -> Vec<(&'static str, CampaignSpec)> {
    let mut huge = CampaignSpec::smoke();
    huge.mdp.resolution_m = 0.002;
    huge.mdp.bound_m = 1.0;
    huge.mdp.ori_bins = 360;
    huge.mdp.states_per_job = 1;
    let mut classification = CampaignSpec::paper();
    if let Some(t) = classification.train.as_mut() {
        t.head = pushgen_proto::Head::Classification;
    }
    let mut randomised = CampaignSpec::paper();
    randomised.rollouts.randomise = Some(pushgen_proto::Randomisation {
        sensor_noise: [0.0, 1.5],
        table_friction: [0.7, 1.3],
        fingertip_friction: [0.7, 1.3],
        mass: [0.5, 2.0],
        centre_of_mass_shift: 0.3,
    });
    vec![
        ("smoke", CampaignSpec::smoke()),
        ("smoke-data-only", CampaignSpec::smoke().with_no_train()),
        ("quick", CampaignSpec::quick()),
        ("paper", CampaignSpec::paper()),
        ("paper-classification", classification),
        ("paper-randomised", randomised),
        ("edge-360m-jobs", huge),
    ]
}

const SHARD_KEY_NEUTRAL: &str = "fuzz-input.safetensors";

fn shard(input: &[u8]) -> Result<(), String> {
    let r = ShardReader::parse(SHARD_KEY_NEUTRAL, input).map_err(|e| e.to_string())?;
    let meta = r.meta().clone();
    // Under the key its writer gives it, the same bytes read the same; under another range's
    // key they are refused.
    let writer = ShardWriter::new(meta.size, meta.sequence_begin, meta.sequence_end);
    let key = writer.key("c");
    let again = ShardReader::parse(&key, input)
        .unwrap_or_else(|e| panic!("refused under its own key {key}: {e}"));
    assert_eq!(again.len(), r.len());
    let other = ShardWriter::new(meta.size, meta.sequence_begin ^ 1, meta.sequence_end).key("c");
    assert!(
        ShardReader::parse(&other, input).is_err(),
        "accepted under {other}"
    );
    // Every record can be taken, and written again gives the same records.
    let mut rewritten = ShardWriter::new(meta.size, meta.sequence_begin, meta.sequence_end);
    for rec in r.records() {
        rewritten
            .push(&rec)
            .unwrap_or_else(|e| panic!("an accepted record is refused by the writer: {e}"));
    }
    let back = ShardReader::parse(&key, &rewritten.to_bytes()).expect("rewritten shard reads");
    assert!(back.records().eq(r.records()), "rewritten records differ");
    assert!(r.sequence_count() <= r.len());
    Ok(())
}

fn shard_seeds() -> Vec<(String, Vec<u8>)> {
    let size = CuboidSize::parse_cm("6x14").unwrap();
    // A cuboid seen in a 10 x 20 block of pixels, as the camera sees one.
    let obs: Vec<f32> = (0..pushgen_artifacts::shard::OBS_LEN)
        .map(|i| {
            let (row, col) = ((i % 10_000) / 100, i % 100);
            if (40..50).contains(&row) && (30..50).contains(&col) {
                col as f32 * 0.01 - (i / 10_000) as f32 * 0.2
            } else {
                0.0
            }
        })
        .collect();
    let image = SparseImage::from_dense(&obs);
    let record = |sequence_id: i64, step_id: i64| ShardRecord {
        image: image.pixels(),
        action: [0.03, -0.01],
        state: [0.0, 0.01, 1.5, -0.1, -0.2],
        state_index: 7 + step_id,
        q_values: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, -20.0],
        sequence_id,
        step_id,
    };
    let mut empty = ShardWriter::new(CuboidSize::parse_cm("4x10").unwrap(), 0, 0);
    let mut one = ShardWriter::new(size, 3, 4);
    one.push(&record(3, 0)).unwrap();
    let mut two = ShardWriter::new(size, 10, 12);
    two.push(&record(10, 0)).unwrap();
    two.push(&record(11, 0)).unwrap();
    let mut seeds = vec![
        ("empty.safetensors".to_string(), empty.to_bytes().to_vec()),
        ("one-record.safetensors".into(), one.to_bytes().to_vec()),
        ("two-sequences.safetensors".into(), two.to_bytes().to_vec()),
    ];
    // Hand-made: the empty shard's header claiming 10^12 records, and a header length far past
    // the end of the file.
    let mut claims = empty.to_bytes().to_vec();
    replace_in_header(
        &mut claims,
        8,
        "\"shape\":[0,2]",
        "\"shape\":[1000000000000,2]",
    );
    seeds.push(("edge-claims-1e12-pixels.safetensors".into(), claims));
    // A dense shard of the format before sparse observations (version 1), which still reads.
    seeds.push((
        "v1-dense-two-sequences.safetensors".into(),
        include_bytes!("../../artifacts/tests/fixtures/shard-v1.safetensors").to_vec(),
    ));
    let mut long_header = empty.to_bytes().to_vec();
    long_header[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    seeds.push(("edge-header-length-max.safetensors".into(), long_header));
    empty = ShardWriter::new(size, 5, 5);
    seeds.push(("empty-6x14.safetensors".into(), empty.to_bytes().to_vec()));
    seeds
}

/// Replaces `from` by `to` in the JSON header that follows a length field of `width` bytes at
/// the start of `bytes`, and rewrites the length.
fn replace_in_header(bytes: &mut Vec<u8>, width: usize, from: &str, to: &str) {
    let mut len = [0u8; 8];
    len[..width].copy_from_slice(&bytes[..width]);
    let hlen = u64::from_le_bytes(len) as usize;
    let header = String::from_utf8(bytes[width..width + hlen].to_vec()).unwrap();
    assert!(header.contains(from), "{from} is not in the header");
    let header = header.replacen(from, to, 1);
    let mut out = (header.len() as u64).to_le_bytes()[..width].to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&bytes[width + hlen..]);
    *bytes = out;
}

/// The framing of `transitions.bin` and `expert.bin`: the header length (u32 at 13, the
/// JSON from 17), then the trailing sha256.
// `&mut Vec`: it is a `Target::fixup`, whose other fixups may resize the input.
#[allow(clippy::ptr_arg)]
fn mdp_fixup(input: &mut Vec<u8>) {
    resync_json_length(input, 13, 4);
    reseal_sha256_trailer(input);
}

fn transitions(input: &[u8]) -> Result<(), String> {
    let t = TransitionTable::from_bytes(input).map_err(|e| e.to_string())?;
    let back = TransitionTable::from_bytes(&t.to_bytes()).expect("a table reads back");
    assert_eq!(back, t);
    let mut successors = 0usize;
    for s in t.states.clone() {
        for a in 0..pushgen_sim::mdp::ACTIONS {
            successors += t.successors(s, a).count();
        }
    }
    assert_eq!(successors, t.next.len());
    Ok(())
}

fn expert(input: &[u8]) -> Result<(), String> {
    let solution = Solution::from_bytes(input).map_err(|e| e.to_string())?;
    let back = Solution::from_bytes(&solution.to_bytes()).expect("a solution reads back");
    assert!(
        back.to_bytes() == solution.to_bytes(),
        "solution round trip"
    );
    let policy = ExpertPolicy::new(Arc::new(solution));
    for (x, y) in [(0.0, 0.0), (0.3, -0.2), (-5.0, 5.0)] {
        let scene = SceneState {
            cuboid: Pose2::from_deg(0.01, 0.0, 40.0),
            fingertip: Vec2::new(x, y),
        };
        policy.decide(&scene);
    }
    Ok(())
}

/// The smallest valid MDP: 2 x 2 cells of 5 cm and 12 orientation bins (48 states), one
/// sample per (state, action).
fn tiny_params() -> TransitionParams {
    TransitionParams {
        cuboid: CuboidParams::new(CuboidSize::parse_cm("6x14").unwrap()),
        physics: PhysicsParams::default(),
        space: StateSpace {
            x_min: -0.05,
            x_max: 0.05,
            y_min: -0.05,
            y_max: 0.05,
            cell: 0.05,
            ori_bins: 12,
        },
        samples: 1,
        seed: 1,
        randomisation: pushgen_sim::evaluation::Randomisation::NONE,
    }
}

fn tiny_table(states: std::ops::Range<usize>) -> TransitionTable {
    estimate_transitions(&tiny_params(), states, &|_| {}).expect("the tiny MDP samples")
}

fn transitions_seeds() -> Vec<(String, Vec<u8>)> {
    let whole = tiny_table(0..48);
    let mut seeds = vec![
        ("whole-48-states.bin".to_string(), whole.to_bytes()),
        ("chunk-8-16.bin".into(), tiny_table(8..16).to_bytes()),
        ("chunk-empty.bin".into(), tiny_table(5..5).to_bytes()),
    ];
    // Hand-made: a chunk whose header claims 10^12 successors, checksum intact.
    let mut claims = tiny_table(8..9).to_bytes();
    claims.truncate(claims.len() - 32);
    let n_next = tiny_table(8..9).next.len();
    replace_in_header_at(&mut claims, &format!(",{n_next}]"), ",1000000000000]");
    claims.extend_from_slice(&[0; 32]);
    mdp_fixup(&mut claims);
    seeds.push(("edge-claims-1e12-successors.bin".into(), claims));
    seeds
}

/// [`replace_in_header`] for the MDP files' header (a u32 length at 13), checksum left stale.
fn replace_in_header_at(body: &mut Vec<u8>, from: &str, to: &str) {
    let mut tail = body.split_off(13);
    replace_in_header(&mut tail, 4, from, to);
    body.extend_from_slice(&tail);
}

fn expert_seeds() -> Vec<(String, Vec<u8>)> {
    let solution =
        value_iteration(&tiny_table(0..48), &SolveParams::default()).expect("the tiny MDP solves");
    let mut seeds = vec![("solution-48-states.bin".to_string(), solution.to_bytes())];
    // Hand-made: the header of a space of 50 x 50 cells (30,000 states) over the arrays of
    // 48, checksum intact.
    let mut claims = solution.to_bytes();
    claims.truncate(claims.len() - 32);
    replace_in_header_at(&mut claims, "\"cell\":0.05", "\"cell\":0.002");
    replace_in_header_at(&mut claims, "\"lens\":[48]", "\"lens\":[30000]");
    claims.extend_from_slice(&[0; 32]);
    mdp_fixup(&mut claims);
    seeds.push(("edge-larger-space.bin".into(), claims));
    seeds
}
