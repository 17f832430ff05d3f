//! Eval records and the Table I report: JSON field names, aggregation of the "all" rows with
//! their own Wilson intervals, missing cells, Markdown, JSON, the PNG plots and rollout strips
//! (decoded and checked for what they must show). Set `PUSHGEN_REPORT_OUT=DIR` to keep the
//! rendered files for a look.

use pushgen_artifacts::report::{POLICIES, plot_success_png, plot_travel_png};
use pushgen_artifacts::{
    ArtifactKind, ArtifactRef, ArtifactStore, DatasetCounts, EvalRecord, LossPoint, Provenance,
    RenderedReport, Split, Table1, example_strips, render_rollout_strip, sha256_hex,
};
use pushgen_core::Randomisation;
use pushgen_sim::baseline::BaselinePolicy;
use pushgen_sim::evaluation::{EvalProtocol, EvalSummary, TrialResult, evaluate, wilson_interval};
use pushgen_sim::geometry::in_goal_region;
use pushgen_sim::{CuboidParams, CuboidSize, PhysicsParams, Policy, PushWorld, SceneState, Shape};
use tiny_skia::Pixmap;

/// A summary with `successes` of `trials`, successful trials travelling `travel` m in `pushes`.
fn summary(
    policy: &str,
    size: (f64, f64),
    trials: usize,
    successes: usize,
    travel: f64,
    pushes: usize,
) -> EvalSummary {
    let results: Vec<TrialResult> = (0..trials)
        .map(|i| TrialResult {
            index: i,
            success: i < successes,
            pushes: if i < successes { pushes } else { 50 },
            travel_m: if i < successes { travel } else { 1.0 },
            final_ori_deg: if i < successes { 90.0 } else { 10.0 },
            error: None,
        })
        .collect();
    EvalSummary {
        policy: policy.into(),
        size_cm: size,
        shape: Default::default(),
        trials,
        successes,
        success_rate: successes as f64 / trials as f64,
        success_ci95: wilson_interval(successes, trials),
        mean_travel_m: (successes > 0).then_some(travel),
        mean_pushes: (successes > 0).then_some(pushes as f64),
        results,
        example: None,
    }
}

fn campaign_records(with_learned: bool) -> Vec<EvalRecord> {
    let mut v = vec![];
    for (size, base_travel) in [((6.0, 14.0), 0.27), ((4.0, 10.0), 0.23)] {
        v.push(EvalRecord::new(
            Split::Training,
            summary("baseline", size, 50, 50, base_travel, 6),
        ));
        v.push(EvalRecord::new(
            Split::Training,
            summary("expert", size, 50, 49, 0.15, 5),
        ));
        if with_learned {
            v.push(EvalRecord::new(
                Split::Training,
                summary("learned", size, 50, 47, 0.18, 6),
            ));
        }
    }
    for size in [(7.0, 20.0), (5.0, 13.0)] {
        v.push(EvalRecord::new(
            Split::Novel,
            summary("baseline", size, 50, 50, 0.29, 7),
        ));
        if with_learned {
            v.push(EvalRecord::new(
                Split::Novel,
                summary("learned", size, 50, 0, 0.0, 0),
            ));
        }
    }
    v
}

fn dataset() -> DatasetCounts {
    DatasetCounts {
        pairs: 81_234,
        sequences: 8_000,
        shards: 160,
    }
}

const SPEC_TOML: &str = "name = \"lineage\"\nseed = 7\n";

fn provenance() -> Provenance {
    Provenance {
        spec_toml: SPEC_TOML.into(),
        dataset_sha256: Some("d".repeat(64)),
    }
}

fn artifact(key: &str, kind: ArtifactKind, byte: &str) -> ArtifactRef {
    ArtifactRef {
        key: key.into(),
        kind,
        size_bytes: 10,
        records: 0,
        sha256: byte.repeat(32),
    }
}

#[test]
fn the_table_names_the_spec_dataset_checkpoint_and_variant_it_came_from() {
    let ckpt = artifact(
        "campaigns/c5/checkpoints/step-00000500-0123456789abcdef.json",
        ArtifactKind::CheckpointMeta,
        "c1",
    );
    let weights = artifact(
        "campaigns/c5/checkpoints/step-00000500-0123456789abcdef.safetensors",
        ArtifactKind::Checkpoint,
        "c2",
    );
    let records: Vec<EvalRecord> = campaign_records(true)
        .into_iter()
        .map(|r| match r.summary.policy.as_str() {
            "learned" => r
                .built_from(vec![weights.clone(), ckpt.clone()])
                .with_variant("paper"),
            "expert" => {
                let key = pushgen_artifacts::keys::expert_key("c5", r.size().unwrap());
                r.built_from(vec![artifact(&key, ArtifactKind::Expert, "e0")])
            }
            _ => r,
        })
        .collect();
    let t = Table1::build(&records, dataset(), &provenance()).unwrap();
    let l = &t.lineage;
    assert_eq!(l.spec_sha256, sha256_hex(SPEC_TOML.as_bytes()));
    assert_eq!(l.dataset_sha256.as_deref(), Some(&*"d".repeat(64)));
    let policies: Vec<&str> = l.columns.iter().map(|c| c.policy.as_str()).collect();
    assert_eq!(policies, ["baseline", "expert", "learned"]);
    assert!(l.columns[0].built_from.is_empty() && l.columns[0].variant.is_none());
    // Two expert files, one per training size; the one checkpoint of all learned cells, meta
    // first (sorted by key).
    assert_eq!(l.columns[1].built_from.len(), 2);
    // Keys below the campaign's prefix: the same policy gives the same table in any campaign.
    let relative = |a: &ArtifactRef| ArtifactRef {
        key: pushgen_artifacts::keys::campaign_relative_key(&a.key).to_string(),
        ..a.clone()
    };
    assert_eq!(
        l.columns[2].built_from,
        [relative(&ckpt), relative(&weights)]
    );
    assert_eq!(l.columns[2].variant.as_deref(), Some("paper"));

    let md = t.to_markdown();
    for want in [
        format!("spec: sha256 `{}`", sha256_hex(SPEC_TOML.as_bytes())),
        format!("dataset: sha256 `{}`", "d".repeat(64)),
        "- baseline: built from no artifact".to_string(),
        "- expert, built from:".to_string(),
        "- learned, variant \"paper\", built from:".to_string(),
        format!("`{}` sha256 `{}`", relative(&ckpt).key, ckpt.sha256),
    ] {
        assert!(md.contains(&want), "{want} is not in\n{md}");
    }
    let v: serde_json::Value = serde_json::from_slice(&t.to_json_bytes()).unwrap();
    assert_eq!(
        v["lineage"]["columns"][2]["built_from"][1]["sha256"],
        "c2".repeat(32)
    );
    assert_eq!(Table1::from_json("t.json", &t.to_json_bytes()).unwrap(), t);

    // The report writes the spec whose sha256 the table names, and no other.
    let report = RenderedReport::render(t.clone(), &provenance(), vec![], None).unwrap();
    let (_, spec) = report.files.iter().find(|(n, _)| n == "spec.toml").unwrap();
    assert_eq!(sha256_hex(spec), l.spec_sha256);
    let other = Provenance {
        spec_toml: "name = \"other\"\n".into(),
        ..provenance()
    };
    assert!(RenderedReport::render(t, &other, vec![], None).is_err());

    // A column cannot mix two ways of making its policy.
    let mut mixed = records.clone();
    let i = mixed
        .iter()
        .position(|r| r.summary.policy == "learned")
        .unwrap();
    mixed[i] = mixed[i].clone().with_variant("dagger");
    let e = Table1::build(&mixed, dataset(), &provenance()).unwrap_err();
    assert!(e.to_string().contains("mixes variants"), "{e}");
}

fn keep(name: &str, bytes: &[u8]) {
    if let Ok(dir) = std::env::var("PUSHGEN_REPORT_OUT") {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(std::path::Path::new(&dir).join(name), bytes).unwrap();
    }
}

#[tokio::test]
async fn eval_records_keep_the_cli_field_names_and_round_trip() {
    // A real (short) evaluation of the baseline.
    let size = CuboidSize::parse_cm("6x14").unwrap();
    let world = PushWorld::new(CuboidParams::new(size), PhysicsParams::default()).unwrap();
    let protocol = EvalProtocol {
        trials: 3,
        ..EvalProtocol::default()
    };
    let s = evaluate(&world, || BaselinePolicy::new(size), &protocol);
    let rec = EvalRecord::new(Split::Training, s.clone());
    let v: serde_json::Value = serde_json::from_slice(&rec.to_json_bytes()).unwrap();
    for field in [
        "policy",
        "size_cm",
        "trials",
        "successes",
        "success_rate",
        "success_ci95",
        "mean_travel_m",
        "mean_pushes",
        "split",
        "results",
    ] {
        assert!(v.get(field).is_some(), "missing top-level {field}: {v}");
    }
    assert_eq!(v["policy"], "baseline");
    assert_eq!(v["split"], "training");
    assert_eq!(v["size_cm"], serde_json::json!([6.0, 14.0]));
    assert_eq!(v["trials"], 3);
    assert_eq!(v["success_ci95"].as_array().unwrap().len(), 2);

    let store = ArtifactStore::in_memory();
    let r = rec.write(&store, "c9").await.unwrap();
    assert_eq!(r.key, "campaigns/c9/eval/baseline/6x14.json");
    assert_eq!((r.kind, r.records), (ArtifactKind::Eval, 3));
    assert_eq!(EvalRecord::read(&store, &r).await.unwrap(), rec);

    let mut bad = rec.clone();
    bad.summary.successes = 4;
    assert!(
        bad.write(&store, "c9")
            .await
            .unwrap_err()
            .to_string()
            .contains("4 successes of 3")
    );
    let e = EvalRecord::from_json("k.json", b"{\"policy\": 1}").unwrap_err();
    assert!(e.to_string().contains("k.json"), "{e}");
}

#[test]
fn table_rows_cells_and_all_rows() {
    let t = Table1::build(&campaign_records(true), dataset(), &provenance()).unwrap();
    // Rows: training sizes sorted, then their "all" rows, then the novel ones.
    type Key<'a> = (Split, Option<(f64, f64)>, &'a str);
    let order: Vec<Key<'_>> = t
        .rows
        .iter()
        .map(|r| (r.split, r.size_cm, r.policy.as_str()))
        .collect();
    assert_eq!(order[0], (Split::Training, Some((4.0, 10.0)), "baseline"));
    assert_eq!(order[2], (Split::Training, Some((4.0, 10.0)), "learned"));
    assert_eq!(order[3], (Split::Training, Some((6.0, 14.0)), "baseline"));
    assert_eq!(order[6], (Split::Training, None, "baseline"));
    assert_eq!(order[9], (Split::Novel, Some((5.0, 13.0)), "baseline"));
    assert_eq!(t.rows.len(), 6 + 3 + 4 + 2);

    // The training "all" row of the expert: 98/100, its own Wilson interval.
    let all = t.cell(Split::Training, None, "expert").unwrap();
    assert_eq!((all.trials, all.successes), (100, 98));
    assert_eq!(all.success_ci95, wilson_interval(98, 100));
    assert!((all.success_rate - 0.98).abs() < 1e-12);
    // Travel is averaged over successful trials: baseline 50 x 0.23 and 50 x 0.27.
    let base = t.cell(Split::Training, None, "baseline").unwrap();
    assert!((base.mean_travel_m.unwrap() - 0.25).abs() < 1e-12);
    // Learned on novel sizes: no success at all, so no travel.
    let nl = t.cell(Split::Novel, None, "learned").unwrap();
    assert_eq!((nl.successes, nl.mean_travel_m), (0, None));
    assert!(t.cell(Split::Novel, None, "expert").is_none());

    let md = t.to_markdown();
    assert!(
        md.contains("| split | size (cm) | baseline | expert | learned |"),
        "{md}"
    );
    assert!(
        md.contains("| training | 4x10 | 1.00 [0.93, 1.00] / 0.23 m | 0.98 [0.90, 1.00] / 0.15 m | 0.94 [0.84, 0.98] / 0.18 m |"),
        "{md}"
    );
    assert!(
        md.contains("| novel | 5x13 | 1.00 [0.93, 1.00] / 0.29 m | — | 0.00 [0.00, 0.07] / — |"),
        "{md}"
    );
    assert!(
        md.contains("| **training** | **all** | **1.00 [0.96, 1.00] / 0.25 m** |"),
        "{md}"
    );
    assert!(
        md.contains("81234 image/action pairs in 8000 sequences, 160 shards"),
        "{md}"
    );

    let v: serde_json::Value = serde_json::from_slice(&t.to_json_bytes()).unwrap();
    let row = &v["rows"][0];
    for f in [
        "split",
        "size_cm",
        "policy",
        "trials",
        "successes",
        "success_rate",
        "success_ci95",
        "mean_travel_m",
        "mean_pushes",
    ] {
        assert!(row.get(f).is_some(), "row lacks {f}: {row}");
    }
    assert_eq!(v["rows"][6]["size_cm"], serde_json::Value::Null);
    assert_eq!(
        v["dataset"],
        serde_json::json!({"pairs": 81234, "sequences": 8000, "shards": 160})
    );
    assert_eq!(Table1::from_json("t.json", &t.to_json_bytes()).unwrap(), t);
}

#[test]
fn data_only_campaigns_have_no_learned_cells_and_conflicts_are_refused() {
    let t = Table1::build(&campaign_records(false), dataset(), &provenance()).unwrap();
    assert!(t.rows.iter().all(|r| r.policy != "learned"));
    let md = t.to_markdown();
    assert!(
        md.contains(
            "| training | 6x14 | 1.00 [0.93, 1.00] / 0.27 m | 0.98 [0.90, 1.00] / 0.15 m | — |"
        ),
        "{md}"
    );
    assert!(
        md.contains("| novel | 7x20 | 1.00 [0.93, 1.00] / 0.29 m | — | — |"),
        "{md}"
    );

    let mut dup = campaign_records(false);
    dup.push(dup[0].clone());
    let e = Table1::build(&dup, dataset(), &provenance())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("two baseline results for training size 6x14"),
        "{e}"
    );
    let mut both = campaign_records(false);
    both.push(EvalRecord::new(
        Split::Novel,
        summary("baseline", (4.0, 10.0), 5, 5, 0.2, 3),
    ));
    let e = Table1::build(&both, dataset(), &provenance())
        .unwrap_err()
        .to_string();
    assert!(e.contains("4x10 is in both"), "{e}");
}

#[test]
fn a_table_of_another_shape_names_it_and_one_of_two_shapes_is_refused() {
    let cuboid = Table1::build(&campaign_records(false), dataset(), &provenance()).unwrap();
    assert!(!cuboid.to_markdown().contains("pushed object"));
    assert!(!serde_json::to_string(&cuboid).unwrap().contains("shape"));
    let mut records = campaign_records(false);
    for r in &mut records {
        r.summary.shape = Shape::Capsule;
    }
    let t = Table1::build(&records, dataset(), &provenance()).unwrap();
    assert_eq!(t.shape, Shape::Capsule);
    assert!(
        t.to_markdown()
            .contains("The pushed object is the capsule, not the paper's cuboid"),
        "{}",
        t.to_markdown()
    );
    let json = serde_json::to_string(&t).unwrap();
    assert!(json.contains("\"shape\":\"capsule\""), "{json}");
    records[0].summary.shape = Shape::Ellipsoid;
    let e = Table1::build(&records, dataset(), &provenance())
        .unwrap_err()
        .to_string();
    assert!(e.contains("two shapes"), "{e}");
}

/// Evaluations randomised per trial (`[eval.randomise]`): the table says in what worlds its
/// trials ran, and refuses to mix them with trials of the nominal world.
#[test]
fn a_table_of_randomised_trials_names_their_ranges_and_one_of_two_kinds_is_refused() {
    let nominal = Table1::build(&campaign_records(true), dataset(), &provenance()).unwrap();
    assert_eq!(nominal.trial_randomisation, None);
    assert!(!nominal.to_markdown().contains("world of its own"));
    assert!(
        !serde_json::to_string(&nominal)
            .unwrap()
            .contains("randomisation")
    );
    let ranges = Randomisation {
        mass: [0.5, 2.0],
        centre_of_mass_shift: 0.5,
        ..Randomisation::NONE
    };
    let mut records: Vec<EvalRecord> = campaign_records(true)
        .into_iter()
        .map(|r| r.in_worlds(&ranges))
        .collect();
    let t = Table1::build(&records, dataset(), &provenance()).unwrap();
    assert_eq!(t.trial_randomisation, Some(ranges));
    let md = t.to_markdown();
    assert!(
        md.contains(
            "Every trial ran in a world of its own (the campaign spec's `[eval.randomise]`): \
             sensor noise x0, table friction x1, fingertip friction x1, mass x0.5-2, centre of \
             mass shifted up to 0.5 of the half-sides"
        ),
        "{md}"
    );
    let back: Table1 = serde_json::from_str(&serde_json::to_string(&t).unwrap()).unwrap();
    assert_eq!(back, t);
    // A nominal range records nothing: the same record as one never randomised.
    let mut plain = campaign_records(true).remove(0);
    assert_eq!(plain.clone().in_worlds(&Randomisation::NONE), plain);
    plain = plain.in_worlds(&Randomisation::NONE);
    records[3] = plain;
    let e = Table1::build(&records, dataset(), &provenance())
        .unwrap_err()
        .to_string();
    assert!(e.contains("two kinds of worlds"), "{e}");
    assert!(e.contains("the nominal world"), "{e}");
}

/// Pixels of `png` exactly of colour (r, g, b).
fn count_colour(png: &[u8], rgb: (u8, u8, u8)) -> usize {
    let p = Pixmap::decode_png(png).unwrap();
    p.pixels()
        .iter()
        .filter(|c| (c.red(), c.green(), c.blue()) == rgb && c.alpha() == 255)
        .count()
}

const BASELINE_RGB: (u8, u8, u8) = (76, 114, 176);
const EXPERT_RGB: (u8, u8, u8) = (221, 132, 82);
const LEARNED_RGB: (u8, u8, u8) = (85, 168, 104);

#[test]
fn plots_show_every_policy_present_and_only_those() {
    assert_eq!(POLICIES, ["baseline", "expert", "learned"]);
    let full = Table1::build(&campaign_records(true), dataset(), &provenance()).unwrap();
    let data_only = Table1::build(&campaign_records(false), dataset(), &provenance()).unwrap();
    let s = plot_success_png(&full).unwrap();
    assert_eq!(s, plot_success_png(&full).unwrap(), "deterministic");
    let p = Pixmap::decode_png(&s).unwrap();
    assert!(
        p.width() >= 600 && p.height() >= 400,
        "{}x{}",
        p.width(),
        p.height()
    );
    // Bars of every policy; a bar of 1.0 on 380 px is ~18 x 380 px of its colour.
    for rgb in [BASELINE_RGB, EXPERT_RGB, LEARNED_RGB] {
        assert!(count_colour(&s, rgb) > 18 * 300, "{rgb:?}");
    }
    let d = plot_success_png(&data_only).unwrap();
    assert!(
        count_colour(&d, LEARNED_RGB) == 0,
        "no learned bars or legend in a data-only plot"
    );
    assert!(count_colour(&d, EXPERT_RGB) > 0);
    let tr = plot_travel_png(&full).unwrap();
    assert!(count_colour(&tr, BASELINE_RGB) > count_colour(&tr, EXPERT_RGB));
    // The paper's shape: 8 training sizes (3 policies) and 8 novel ones (no expert).
    let mut paper = vec![];
    let train = [
        (4.0, 10.0),
        (4.0, 12.0),
        (4.0, 14.0),
        (6.0, 10.0),
        (6.0, 14.0),
        (8.0, 14.0),
        (8.0, 16.0),
        (8.0, 18.0),
    ];
    let novel = [
        (4.0, 11.0),
        (4.0, 13.0),
        (5.0, 13.0),
        (5.0, 19.0),
        (6.0, 19.0),
        (6.0, 22.0),
        (7.0, 13.0),
        (7.0, 20.0),
    ];
    for (i, sz) in train.iter().enumerate() {
        for p in POLICIES {
            paper.push(EvalRecord::new(
                Split::Training,
                summary(p, *sz, 50, 50 - i % 3, 0.15 + 0.01 * i as f64, 5),
            ));
        }
    }
    for (i, sz) in novel.iter().enumerate() {
        for p in ["baseline", "learned"] {
            paper.push(EvalRecord::new(
                Split::Novel,
                summary(p, *sz, 50, 50 - i % 4, 0.2 + 0.01 * i as f64, 6),
            ));
        }
    }
    let paper = Table1::build(&paper, dataset(), &provenance()).unwrap();
    assert_eq!(paper.rows.len(), 8 * 3 + 3 + 8 * 2 + 2);
    let ps = plot_success_png(&paper).unwrap();
    let pp = Pixmap::decode_png(&ps).unwrap();
    assert!(pp.width() < 2000, "{}", pp.width());
    keep("success-paper.png", &ps);
    keep("travel-paper.png", &plot_travel_png(&paper).unwrap());
    keep("success.png", &s);
    keep("travel.png", &tr);
    keep("success-data-only.png", &d);
    keep("table1.md", full.to_markdown().as_bytes());
}

/// A short real rollout of the baseline: the initial scene, then the scene after each push.
fn baseline_rollout(size: CuboidSize, pushes: usize) -> Vec<SceneState> {
    let world = PushWorld::new(CuboidParams::new(size), PhysicsParams::default()).unwrap();
    let mut scene = pushgen_sim::evaluation::initial_scene(&world, &EvalProtocol::default(), 2);
    let mut policy = BaselinePolicy::new(size);
    let mut frames = vec![scene];
    for _ in 0..pushes {
        let step = policy.act(None, &scene).unwrap();
        if let Some(last) = step.approach.last() {
            scene.fingertip = *last;
        }
        scene = world.push(&scene, step.push).unwrap().after;
        frames.push(scene);
        if in_goal_region(scene.cuboid.ori_deg()) {
            break;
        }
    }
    frames
}

#[tokio::test]
async fn rollout_strips_and_the_whole_report() {
    let size = CuboidSize::parse_cm("6x14").unwrap();
    let frames = baseline_rollout(size, 5);
    assert!(frames.len() >= 2);
    let png = render_rollout_strip("baseline policy, trial 2", size, &frames).unwrap();
    assert_eq!(
        png,
        render_rollout_strip("baseline policy, trial 2", size, &frames).unwrap(),
        "deterministic"
    );
    let p = Pixmap::decode_png(&png).unwrap();
    let cols = frames.len().min(8) as u32;
    assert_eq!(p.width(), 8 + cols * (260 + 8));
    // The fingertip (red) is drawn in every frame.
    assert!(count_colour(&png, (196, 78, 82)) > 20 * frames.len());
    keep("rollout-baseline-6x14.png", &png);
    // A push of a few pixels still gets its arrow (a short arrow's head once panicked).
    let mut nudged = frames[0];
    nudged.fingertip.x += 0.002;
    assert!(render_rollout_strip("learned policy, trial 0", size, &[frames[0], nudged]).is_ok());
    assert!(render_rollout_strip("baseline policy, trial 2", size, &[]).is_err());
    assert!(render_rollout_strip("baseline policy, trial 2", size, &vec![frames[0]; 65]).is_err());

    // Everything the report job writes, stored under report/.
    let t = Table1::build(&campaign_records(true), dataset(), &provenance()).unwrap();
    let losses = [
        LossPoint {
            step: 250,
            train: 0.42,
            validation: Some(0.47),
        },
        LossPoint {
            step: 500,
            train: 0.21,
            validation: Some(0.26),
        },
    ];
    let report = RenderedReport::render(
        t,
        &provenance(),
        vec![("learned-6x14".into(), png)],
        Some((&losses[..], 64)),
    )
    .unwrap();
    // Both curves are drawn: training in blue, validation in orange.
    let (_, loss_png) = report.files.iter().find(|(n, _)| n == "loss.png").unwrap();
    // (The legend holds 256 pixels of each.)
    assert!(count_colour(loss_png, (76, 114, 176)) > 356);
    assert!(count_colour(loss_png, (221, 132, 82)) > 356);
    keep("loss.png", loss_png);
    let store = ArtifactStore::in_memory();
    let refs = report.write(&store, "c5").await.unwrap();
    let keys: Vec<&str> = refs.iter().map(|r| r.key.as_str()).collect();
    assert_eq!(
        keys,
        [
            "campaigns/c5/report/spec.toml",
            "campaigns/c5/report/table1.md",
            "campaigns/c5/report/table1.json",
            "campaigns/c5/report/success.png",
            "campaigns/c5/report/travel.png",
            "campaigns/c5/report/loss.png",
            "campaigns/c5/report/rollout-learned-6x14.png",
        ]
    );
    assert!(refs.iter().all(|r| r.kind == ArtifactKind::Report));
    assert_eq!(refs[2].records, report.table.rows.len() as u64);
    for r in &refs {
        store.get_verified(r).await.unwrap();
    }
}

/// A real evaluation (the baseline's, 2 trials) recorded as `policy` on `size`.
fn recorded(policy: &str, split: Split, size: &str) -> EvalRecord {
    let size = CuboidSize::parse_cm(size).unwrap();
    let world = PushWorld::new(CuboidParams::new(size), PhysicsParams::default()).unwrap();
    let protocol = EvalProtocol {
        trials: 2,
        ..EvalProtocol::default()
    };
    let mut summary = evaluate(&world, || BaselinePolicy::new(size), &protocol);
    summary.policy = policy.into();
    EvalRecord::new(split, summary)
}

#[test]
fn example_strips_show_the_learned_policy_or_else_the_expert() {
    let mut records = vec![
        recorded("expert", Split::Training, "6x14"),
        recorded("baseline", Split::Training, "6x14"),
        recorded("expert", Split::Training, "4x10"),
        recorded("expert", Split::Training, "8x18"),
        recorded("baseline", Split::Novel, "5x13"),
    ];
    let example = records[0].summary.example.clone().unwrap();
    assert_eq!(
        example.frames.len(),
        records[0].summary.results[example.index].pushes + 1
    );
    assert!(example.success);

    // Data-only: the expert's, on the two smallest training sizes (no novel expert record).
    let names = |strips: &[(String, Vec<u8>)]| -> Vec<String> {
        strips.iter().map(|(n, _)| n.clone()).collect()
    };
    let strips = example_strips(&records).unwrap();
    assert_eq!(names(&strips), ["expert-4x10", "expert-6x14"]);
    for (_, png) in &strips {
        assert!(Pixmap::decode_png(png).is_ok());
    }

    // With the learned policy: only its strips, training sizes first, then one novel size.
    records.push(recorded("learned", Split::Novel, "7x20"));
    records.push(recorded("learned", Split::Novel, "5x13"));
    records.push(recorded("learned", Split::Training, "6x14"));
    let mut without_example = recorded("learned", Split::Training, "4x10");
    without_example.summary.example = None;
    records.push(without_example);
    let strips = example_strips(&records).unwrap();
    assert_eq!(names(&strips), ["learned-6x14", "learned-5x13"]);
    keep("rollout-example-learned-6x14.png", &strips[0].1);

    // Eval records keep the example through their JSON.
    let back = EvalRecord::from_json("k", &records[0].to_json_bytes()).unwrap();
    assert_eq!(back.summary.example, records[0].summary.example);
}
