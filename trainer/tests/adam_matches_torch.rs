//! The Rust Adam (`pushgen_trainer::adam`) against `torch.optim.Adam`: the same parameters,
//! hyper-parameters and gradients go through both for ten steps, and every parameter and both
//! moment estimates must agree after every step. The reference is
//! `trainer/python/adam_reference.py`, run with `.venv/bin/python` (or `PUSHGEN_PYTHON`); when
//! that Python cannot import torch the test is skipped with a notice, and fails instead under
//! `PUSHGEN_REQUIRE_PYTHON=1`.

mod common;

use pushgen_trainer::adam::{Adam, AdamConfig, EXP_AVG_PREFIX, EXP_AVG_SQ_PREFIX};
use serde::Deserialize;
use std::collections::HashMap;
use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use tch::{Kind, Tensor};

/// Steps taken by both optimisers.
const STEPS: usize = 10;

/// Before this step the Rust optimiser is rebuilt from its saved state (what resuming from a
/// checkpoint does), so the comparison also covers `state_tensors` + `restore`.
const RESTORE_BEFORE_STEP: usize = 5;

/// Far from torch's defaults, so that a mix-up of lr, the betas or eps shows: near beta2 =
/// 0.999, ten bias-corrected steps hardly depend on the exact beta2. eps = 1e-6 is of the order
/// of the `tiny` gradients below, so where eps is added changes their updates a lot.
const CONFIG: AdamConfig = AdamConfig {
    lr: 0.05,
    beta1: 0.8,
    beta2: 0.95,
    eps: 1e-6,
};

/// Allowed difference between Rust and torch, relative to the largest magnitude the element
/// takes over the run (a float32 rounding error is relative to the operands, not to a value
/// that happens to pass near zero, as parameters and first moments do here).
///
/// adam.rs issues the same float32 tensor operations in the same order as torch's
/// `_single_tensor_adam`, with the bias corrections in f64 on both sides, and with torch
/// 2.15.0 on CPU the two agree bit for bit. The slack is for another build of torch or
/// libtorch (`PUSHGEN_PYTHON`) whose kernels round differently: each step rounds about ten
/// times per element, so ten steps can differ by about a hundred float32 roundings of
/// f32::EPSILON / 2 = 6e-8 each, 6e-6 in all. Measured against what the test must catch,
/// each made in the Rust optimiser only: beta2 0.951 instead of 0.95 moves `weight[0]` by
/// 2.1e-5 of its scale after step 2, adding eps before the bias correction instead of after
/// moves it by 9.9e-5 after step 1.
const RELATIVE_TOLERANCE: f32 = 1e-5;

/// A parameter tensor and the scale of the gradient of each of its elements.
struct ParamCase {
    name: &'static str,
    shape: &'static [i64],
    initial: &'static [f32],
    grad_scale: &'static [f64],
}

/// Three parameters whose gradients span 1e-7 to 1e3 and change sign every few steps, with
/// one element that never gets a non-zero gradient (its update must stay 0, its denominator
/// eps). Different magnitudes within one tensor make the update depend on the element's own
/// moments, not on a shared scale.
const PARAMS: [ParamCase; 3] = [
    ParamCase {
        name: "weight",
        shape: &[2, 3],
        initial: &[0.5, -1.25, 2.0, -0.75, 1.5, 0.0],
        grad_scale: &[1e-2, 0.3, 1.0, 4.0, 50.0, 1e3],
    },
    ParamCase {
        name: "bias",
        shape: &[3],
        initial: &[0.1, -0.2, 0.3],
        grad_scale: &[0.2, 1.0, 5.0],
    },
    ParamCase {
        name: "tiny",
        shape: &[4],
        initial: &[1.0, -1.0, 0.25, -0.25],
        grad_scale: &[0.0, 1e-7, 1e-6, 1e-5],
    },
];

/// The gradient of element `i` of `case` at `step`: a fixed sequence, out of phase from one
/// element to the next, that grows and changes sign every four or five steps.
fn gradient(case: &ParamCase, step: usize, i: usize) -> f32 {
    let phase = 1.3 * i as f64 + 0.7 * step as f64 + 0.4;
    let growth = 1.0 + step as f64 / 4.0;
    (case.grad_scale[i] * growth * phase.sin()) as f32
}

/// Gradients by step, then parameter, then element.
fn gradients() -> Vec<Vec<Vec<f32>>> {
    (0..STEPS)
        .map(|step| {
            PARAMS
                .iter()
                .map(|case| {
                    (0..case.initial.len())
                        .map(|i| gradient(case, step, i))
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// One parameter's values and moments after a step, flattened in row-major order.
#[derive(Debug, Deserialize)]
struct ParamState {
    param: Vec<f32>,
    exp_avg: Vec<f32>,
    exp_avg_sq: Vec<f32>,
}

/// What `adam_reference.py` writes.
#[derive(Debug, Deserialize)]
struct Reference {
    torch: String,
    steps: Vec<HashMap<String, ParamState>>,
}

/// Whether the Python can import torch; panics under `PUSHGEN_REQUIRE_PYTHON=1` when not.
fn torch_available() -> bool {
    common::python_can_import("torch", "adam_matches_torch", "run scripts/setup-torch.sh")
}

/// Runs `adam_reference.py` on the cases and gradients.
fn run_torch(grads: &[Vec<Vec<f32>>]) -> Reference {
    let spec = serde_json::json!({
        "lr": CONFIG.lr,
        "beta1": CONFIG.beta1,
        "beta2": CONFIG.beta2,
        "eps": CONFIG.eps,
        "params": PARAMS.iter().map(|c| serde_json::json!({
            "name": c.name,
            "shape": c.shape,
            "values": c.initial,
        })).collect::<Vec<_>>(),
        "grads": grads,
    });
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/adam_reference.py");
    let mut child = Command::new(common::python())
        .arg(&script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(spec.to_string().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.detach().reshape([-1])).unwrap()
}

/// Rebuilds `adam` from copies of its state tensors, as loading a checkpoint does.
fn save_and_restore(adam: &Adam, params: &[(String, Tensor)]) -> Adam {
    let mut saved: HashMap<String, Tensor> = adam
        .state_tensors(params)
        .into_iter()
        .map(|(name, t)| (name, t.copy()))
        .collect();
    let restored = Adam::restore(*adam.config(), params, adam.step_count(), &mut saved).unwrap();
    assert!(saved.is_empty(), "unused state: {:?}", saved.keys());
    restored
}

/// Runs the Rust Adam the way `train_step` does (zero the gradients, backward, step), with a
/// loss `sum(p * g)` whose gradient with respect to `p` is exactly `g`.
fn run_rust(grads: &[Vec<Vec<f32>>]) -> Vec<HashMap<String, ParamState>> {
    let params: Vec<(String, Tensor)> = PARAMS
        .iter()
        .map(|c| {
            let p = Tensor::from_slice(c.initial)
                .reshape(c.shape)
                .set_requires_grad(true);
            (c.name.to_string(), p)
        })
        .collect();
    let mut adam = Adam::new(CONFIG, &params);
    let mut states = Vec::new();
    for (step, step_grads) in grads.iter().enumerate() {
        if step == RESTORE_BEFORE_STEP {
            adam = save_and_restore(&adam, &params);
        }
        Adam::zero_grad(&params);
        let loss = params
            .iter()
            .zip(step_grads)
            .map(|((_, p), g)| (p * Tensor::from_slice(g).reshape(p.size())).sum(Kind::Float))
            .reduce(|a, b| a + b)
            .unwrap();
        loss.backward();
        adam.step(&params);
        let mut moments: HashMap<String, Tensor> =
            adam.state_tensors(&params).into_iter().collect();
        let mut moment =
            |prefix: &str, name: &str| to_vec(&moments.remove(&format!("{prefix}{name}")).unwrap());
        states.push(
            params
                .iter()
                .map(|(name, p)| {
                    let state = ParamState {
                        param: to_vec(p),
                        exp_avg: moment(EXP_AVG_PREFIX, name),
                        exp_avg_sq: moment(EXP_AVG_SQ_PREFIX, name),
                    };
                    (name.clone(), state)
                })
                .collect(),
        );
    }
    assert_eq!(adam.step_count(), STEPS as u64);
    states
}

/// Picks one quantity out of a parameter's state.
type Quantity = fn(&ParamState) -> &[f32];

/// The three quantities compared, by name.
const QUANTITIES: [(&str, Quantity); 3] = [
    ("param", |s| &s.param),
    ("exp_avg", |s| &s.exp_avg),
    ("exp_avg_sq", |s| &s.exp_avg_sq),
];

/// One quantity of parameter `name` after each step.
fn series<'a>(
    states: &'a [HashMap<String, ParamState>],
    name: &str,
    get: Quantity,
) -> Vec<&'a [f32]> {
    states.iter().map(|s| get(&s[name])).collect()
}

/// Checks one quantity of one parameter after every step (`rust[step][element]` against
/// `torch[step][element]`) and returns the largest difference found relative to its scale.
fn compare(what: &str, rust: &[&[f32]], torch: &[&[f32]]) -> f32 {
    assert_eq!(rust.len(), torch.len(), "{what}: step counts differ");
    let len = torch[0].len();
    let mut worst = 0f32;
    for i in 0..len {
        let scale = rust
            .iter()
            .chain(torch)
            .map(|values| values[i].abs())
            .fold(0f32, f32::max);
        for (step, (r, t)) in rust.iter().zip(torch).enumerate() {
            assert_eq!(
                r.len(),
                len,
                "{what} after step {}: lengths differ",
                step + 1
            );
            // A scale of 0 means both sides held 0 throughout.
            let relative = if scale == 0.0 {
                0.0
            } else {
                (r[i] - t[i]).abs() / scale
            };
            assert!(
                relative <= RELATIVE_TOLERANCE,
                "{what}[{i}] after step {}: rust {:e}, torch {:e} (difference {relative:e} of \
                 the element's scale {scale:e}, more than {RELATIVE_TOLERANCE:e})\n\
                 rust  {r:?}\ntorch {t:?}",
                step + 1,
                r[i],
                t[i],
            );
            worst = worst.max(relative);
        }
    }
    worst
}

#[test]
fn every_parameter_and_moment_matches_torch_adam_after_every_step() {
    if !torch_available() {
        return;
    }
    tch::set_num_threads(1);
    let grads = gradients();
    let reference = run_torch(&grads);
    let rust = run_rust(&grads);
    assert_eq!(
        reference.steps.len(),
        STEPS,
        "torch took the wrong number of steps"
    );
    let mut worst = 0f32;
    for case in &PARAMS {
        for (quantity, get) in QUANTITIES {
            let what = format!("{} {quantity}", case.name);
            let (r, t) = (
                series(&rust, case.name, get),
                series(&reference.steps, case.name, get),
            );
            worst = worst.max(compare(&what, &r, &t));
        }
    }
    eprintln!(
        "adam_matches_torch: torch {}, largest relative difference {worst:e}",
        reference.torch
    );
    // Not vacuous: every element with a non-zero gradient moved, the one without did not.
    let last = &reference.steps[STEPS - 1];
    for case in &PARAMS {
        for (i, (&end, &start)) in last[case.name].param.iter().zip(case.initial).enumerate() {
            let moved = (end - start).abs();
            if case.grad_scale[i] == 0.0 {
                assert_eq!(moved, 0.0, "{}[{i}] had no gradient but moved", case.name);
            } else {
                assert!(moved > 1e-3, "{}[{i}] hardly moved: {moved:e}", case.name);
            }
        }
    }
}
