//! The `pushgen` command as its users call it.

use std::process::Command;

fn pushgen(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pushgen"))
        .args(args)
        .output()
        .expect("run pushgen")
}

/// Runs `pushgen args` (which must end in `--json`), asserts it succeeded and parses its JSON.
fn pushgen_json(args: &[&str]) -> serde_json::Value {
    let out = pushgen(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn push_json_reports_poses_travel_and_contact() {
    let v = pushgen_json(&[
        "push",
        "--size",
        "6x14",
        "--ori",
        "0",
        "--fingertip",
        "0.049,-0.0405",
        "--dir",
        "0,1",
        "--dist",
        "0.03",
        "--json",
    ]);
    assert_eq!(v["before"]["x"], 0.0);
    assert_eq!(v["contact"], true);
    assert!((v["fingertip_travel_m"].as_f64().unwrap() - 0.03).abs() < 1e-12);
    let ori = v["after"]["ori_deg"].as_f64().unwrap();
    assert!(
        ori > 3.0 && ori < 30.0,
        "an off-centre push turns the cuboid: {ori}"
    );
    assert!(v["after"]["y"].as_f64().unwrap() > 0.01);
}

#[test]
fn shapes_are_pushed_evaluated_and_named_and_an_unknown_shape_is_refused() {
    let v = pushgen_json(&[
        "push",
        "--size",
        "6x14",
        "--shape",
        "capsule",
        "--ori",
        "0",
        "--fingertip",
        "0.049,-0.045",
        "--dir",
        "0,1",
        "--dist",
        "0.03",
        "--json",
    ]);
    assert_eq!(v["shape"], "capsule");
    assert_eq!(v["contact"], true, "{v}");
    let v = pushgen_json(&[
        "eval",
        "--policy",
        "baseline",
        "--shape",
        "ellipsoid",
        "--size",
        "7x20",
        "--trials",
        "3",
        "--json",
    ]);
    assert_eq!(v["shape"], "ellipsoid");
    assert_eq!(v["trials"], 3);
    let out = pushgen(&[
        "eval", "--policy", "baseline", "--shape", "ball", "--size", "6x14",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("ball") && err.contains("ellipsoid, capsule"),
        "{err}"
    );
}

#[test]
fn push_that_misses_reports_no_contact_and_no_motion() {
    let out = pushgen(&[
        "push",
        "--size",
        "4x10",
        "--ori",
        "45",
        "--fingertip",
        "-0.3,-0.3",
        "--dir",
        "1,0",
        "--dist",
        "0.02",
        "--json",
    ]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["contact"], false);
    assert_eq!(v["after"], v["before"]);
    assert!((v["fingertip_after"][0].as_f64().unwrap() + 0.28).abs() < 1e-12);
}

/// A centre push of a cuboid whose centre of mass lies towards one end turns it (the heavier
/// end lags), the mirror shift the other way; shifts are refused beyond the object.
#[test]
fn an_off_centre_mass_turns_a_centre_push_and_eval_names_the_shift() {
    let centre_push = |offset: &str| {
        pushgen_json(&[
            "push",
            "--size",
            "6x14",
            "--ori",
            "0",
            "--fingertip",
            "0,-0.0405",
            "--dir",
            "0,1",
            "--dist",
            "0.03",
            "--com-offset",
            offset,
            "--json",
        ])["after"]["ori_deg"]
            .as_f64()
            .unwrap()
    };
    let wrapped = |deg: f64| if deg > 90.0 { deg - 180.0 } else { deg };
    let (right, left) = (
        wrapped(centre_push("0.035,0")),
        wrapped(centre_push("-0.035,0")),
    );
    assert!(right < -2.0 && left > 2.0, "{right} / {left} degrees");
    let baseline_with_shift = |shift: &str| {
        pushgen(&[
            "eval",
            "--policy",
            "baseline",
            "--size",
            "6x14",
            "--trials",
            "3",
            "--com-shift",
            shift,
            "--json",
        ])
    };
    let out = baseline_with_shift("-0.5,0.25");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let eval: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        eval["physics_perturbation"]["com_shift"],
        serde_json::json!([-0.5, 0.25])
    );
    let out = baseline_with_shift("0.9,0");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("com_shift"));
}

/// `--randomise` gives every trial physics of its own, drawn from the seed: the same command
/// gives the same trials, the evaluation says what it drew from, and the trials differ from
/// the nominal world's. A range the object cannot take is refused before any trial.
#[test]
fn eval_randomise_draws_each_trials_physics_from_the_seed() {
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval", "--policy", "baseline", "--size", "6x14", "--trials", "8", "--json",
        ];
        args.extend_from_slice(extra);
        pushgen(&args)
    };
    let ranges = "table_friction = [0.3, 2.5], mass = [0.5, 2.0], centre_of_mass_shift = 0.7";
    let randomised = eval(&["--randomise", ranges]);
    assert!(
        randomised.status.success(),
        "{}",
        String::from_utf8_lossy(&randomised.stderr)
    );
    assert_eq!(randomised.stdout, eval(&["--randomise", ranges]).stdout);
    let json: serde_json::Value = serde_json::from_slice(&randomised.stdout).unwrap();
    assert_eq!(
        json["randomisation"]["table_friction"],
        serde_json::json!([0.3, 2.5])
    );
    assert_eq!(json["randomisation"]["centre_of_mass_shift"], 0.7);
    let nominal = eval(&[]);
    assert!(nominal.status.success());
    let nominal: serde_json::Value = serde_json::from_slice(&nominal.stdout).unwrap();
    assert!(nominal.get("randomisation").is_none());
    assert_ne!(json["mean_travel_m"], nominal["mean_travel_m"]);

    let unknown = eval(&["--randomise", "friction = [0.7, 1.3]"]);
    assert!(!unknown.status.success());
    let err = String::from_utf8_lossy(&unknown.stderr);
    assert!(err.contains("[rollouts.randomise]"), "{err}");
    // A fixed shift of 0.5 plus draws of up to 0.5 could put the centre of mass outside.
    let too_far = eval(&[
        "--com-shift",
        "0.5,0",
        "--randomise",
        "centre_of_mass_shift = 0.5",
    ]);
    assert!(!too_far.status.success());
    let err = String::from_utf8_lossy(&too_far.stderr);
    assert!(err.contains("com"), "{err}");
}

#[test]
fn bad_input_gets_a_clear_error() {
    let out = pushgen(&[
        "push",
        "--size",
        "2x14",
        "--ori",
        "0",
        "--fingertip",
        "0,-0.1",
        "--dir",
        "0,1",
        "--dist",
        "0.03",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("3..=30 cm"), "{err}");
    let out = pushgen(&[
        "push",
        "--size",
        "6x14",
        "--ori",
        "0",
        "--fingertip",
        "0,0",
        "--dir",
        "0,1",
        "--dist",
        "0.03",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("overlaps the cuboid"));
    let out = pushgen(&[
        "push",
        "--size",
        "6x14",
        "--ori",
        "0",
        "--fingertip",
        "0;1",
        "--dir",
        "0,1",
        "--dist",
        "0.03",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--fingertip expects two numbers"));
}

#[test]
fn render_writes_the_top_view_the_channels_and_a_push_strip() {
    let dir = tempfile::tempdir().unwrap();
    let out = pushgen(&[
        "render",
        "--size",
        "6x14",
        "--seed",
        "7",
        "--pushes",
        "3",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for name in [
        "scene.png",
        "observation_x.png",
        "observation_y.png",
        "pushes.png",
    ] {
        let bytes = std::fs::read(dir.path().join(name)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{name} is not a PNG");
    }
    // Same seed, same pictures.
    let again = tempfile::tempdir().unwrap();
    pushgen(&[
        "render",
        "--size",
        "6x14",
        "--seed",
        "7",
        "--pushes",
        "3",
        "--out",
        again.path().to_str().unwrap(),
    ]);
    assert_eq!(
        std::fs::read(dir.path().join("pushes.png")).unwrap(),
        std::fs::read(again.path().join("pushes.png")).unwrap()
    );
}

#[test]
fn bench_sim_prints_the_three_figures() {
    let out = pushgen(&[
        "bench",
        "sim",
        "--json",
        "--repeats",
        "1",
        "--run-seconds",
        "0.02",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in [
        "contact_pushes_per_s",
        "miss_pushes_per_s",
        "observations_per_s",
    ] {
        assert!(v[k].as_f64().unwrap() > 0.0, "{k}");
    }
}

#[test]
fn expert_beats_the_baseline_travel_and_evaluations_are_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let out = pushgen(&[
        "expert",
        "build",
        "--size",
        "4x10",
        "--samples",
        "2",
        "--out",
        d,
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let eval = |policy: &str| -> serde_json::Value {
        let mut args = vec![
            "eval", "--policy", policy, "--size", "4x10", "--trials", "20", "--seed", "3", "--json",
        ];
        if policy == "expert" {
            args.extend(["--expert", d]);
        }
        let out = pushgen(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let (expert, baseline) = (eval("expert"), eval("baseline"));
    for v in [&expert, &baseline] {
        for k in [
            "policy",
            "size_cm",
            "trials",
            "successes",
            "success_rate",
            "success_ci95",
            "mean_travel_m",
            "mean_pushes",
        ] {
            assert!(!v[k].is_null(), "{k} missing in {v}");
        }
        assert!(v["success_rate"].as_f64().unwrap() >= 0.9, "{v}");
    }
    let travel = |v: &serde_json::Value| v["mean_travel_m"].as_f64().unwrap();
    assert!(
        travel(&expert) < travel(&baseline),
        "expert {expert} vs baseline {baseline}"
    );
    assert_eq!(
        eval("expert"),
        expert,
        "the same seed must give the same trials"
    );
    // An expert built for another size is refused, naming both sizes.
    let out = pushgen(&[
        "eval", "--policy", "expert", "--expert", d, "--size", "6x14", "--trials", "2",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("built for a 4x10 cm cuboid, not a 6x14 cm cuboid"),
        "{err}"
    );
    // A damaged expert file is refused.
    let path = dir.path().join("expert.bin");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&path, bytes).unwrap();
    let out = pushgen(&[
        "eval", "--policy", "expert", "--expert", d, "--size", "4x10", "--trials", "2",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("checksum"));
}

#[test]
fn eval_without_an_expert_directory_says_what_to_do() {
    let out = pushgen(&["eval", "--policy", "expert", "--size", "6x14"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--expert DIR"));
    let out = pushgen(&[
        "eval",
        "--policy",
        "expert",
        "--size",
        "6x14",
        "--expert",
        "/nonexistent/x",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("pushgen expert build --size 6x14"));
}
