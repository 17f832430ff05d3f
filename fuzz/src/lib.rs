//! A small mutation fuzzer for pushgen's readers of untrusted bytes, on the stable toolchain
//! (cargo-fuzz needs nightly, which CI machines do not have).
//!
//! A [`Target`] is a reader wrapped to take one input: it returns `Err` with the reader's
//! error for an input the reader refuses, and panics for anything else wrong (an invariant
//! such as "what was read writes back to the same thing"). Per target the engine runs every
//! seed of `fuzz/corpus/<target>/`, then inputs made by stacking [`mutate`] operations on the
//! seeds (with the target's [`fixup`] applied to most), until N executions or S seconds.
//! What counts as a crash:
//!
//! - a panic (caught with `catch_unwind`; the input and message go to `fuzz/crashes/`);
//! - an error with no text (every refusal must say what is wrong);
//! - an allocation beyond 64 MiB plus 64 bytes per input byte while one input runs (the cap
//!   makes the allocation fail: a header claiming 10^12 elements must be refused before
//!   anything is allocated for it), and a stack overflow on the 2 MiB stack tokio gives its
//!   workers: both abort the process, so every run is a child process under a supervisor that,
//!   on an abort, replays the child's deterministic sequence of inputs, this time writing each
//!   one to disk before running it, to recover the input that aborted.
//!
//! Binaries: `pushgen-fuzz` (the spec, shard, transition-table and expert targets) and the
//! trainer's `fuzz_checkpoint` example (checkpoints need libtorch, which only the trainer
//! links); both take the command line of [`main`].

pub mod fixup;
pub mod mutate;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use mutate::Mutator;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::FileExt;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Every allocation of a fuzzing process goes through this cap, which [`execute`] lowers to
/// the budget of the input being run.
#[global_allocator]
static ALLOCATOR: cap::Cap<std::alloc::System> = cap::Cap::new(std::alloc::System, usize::MAX);

/// Bytes one input may allocate on top of what was live before it ran: a fixed allowance for
/// the readers' own structures plus a multiple of the input's size.
pub fn allocation_budget(input_len: usize) -> usize {
    (64 << 20) + 64 * input_len
}

/// The stack each input runs on: tokio's worker threads' (the coordinator's RPCs parse specs
/// on them), smaller than a main thread's 8 MiB.
const STACK_BYTES: usize = 2 << 20;

/// Where the seed corpus is kept: `fuzz/corpus/<target>/` in the repository.
pub const DEFAULT_CORPUS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/corpus");
/// Where crashing inputs are written (ignored by git).
pub const DEFAULT_CRASHES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/crashes");

/// One reader under test.
pub struct Target {
    /// The name on the command line and of its corpus directory.
    pub name: &'static str,
    /// What it reads, for `list`.
    pub about: &'static str,
    /// Runs the reader on one input: `Err` with the reader's error when it refuses it; a
    /// panic when an invariant fails.
    pub run: fn(&[u8]) -> std::result::Result<(), String>,
    /// Repairs framing (lengths, checksums) of a mutated input; see [`fixup`].
    pub fixup: fn(&mut Vec<u8>),
    /// Tokens of the format for the dictionary mutation.
    pub dictionary: &'static [&'static str],
    /// The seed corpus, made with the project's own writers: (file name, bytes).
    pub seeds: fn() -> Vec<(String, Vec<u8>)>,
    /// A check of the engine itself (a planted crash), run only when named and given no
    /// seeds in the repository.
    pub self_check: bool,
}

/// A fixup that changes nothing.
pub fn no_fixup(_: &mut Vec<u8>) {}

/// The command line shared by the fuzzing binaries.
#[derive(Parser)]
#[command(about = "Mutation fuzzing of pushgen's readers (see fuzz/README in the lib docs)")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(clap::Args, Clone)]
struct RunArgs {
    /// Stop each target after this many executions.
    #[arg(long, default_value_t = 1_000_000)]
    execs: u64,
    /// Stop each target after this many seconds, whichever comes first.
    #[arg(long, default_value_t = 3600.0)]
    seconds: f64,
    /// Seed of the mutations (a run is a pure function of the seed and the corpus).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The seed corpus: one directory per target.
    #[arg(long, default_value = DEFAULT_CORPUS)]
    corpus: PathBuf,
    /// Where crashing inputs are written.
    #[arg(long, default_value = DEFAULT_CRASHES)]
    crashes: PathBuf,
}

#[derive(Subcommand)]
enum Cmd {
    /// Lists the targets.
    List,
    /// Fuzzes the named targets (all when none is named), one after the other; exits 1 when
    /// any input crashed.
    Run {
        /// Targets to run.
        targets: Vec<String>,
        #[command(flatten)]
        args: RunArgs,
    },
    /// Writes each target's seed corpus (made with the project's writers) under DIR/<target>/.
    Seeds {
        /// The corpus directory.
        #[arg(long, default_value = DEFAULT_CORPUS)]
        out: PathBuf,
    },
    /// Runs one target on the given files (to reproduce a crash); exits 1 if one crashes.
    Exec {
        /// The target.
        target: String,
        /// Input files.
        files: Vec<PathBuf>,
    },
    /// The supervised child of `run` (not for direct use).
    #[command(hide = true)]
    Child {
        target: String,
        #[command(flatten)]
        args: RunArgs,
        /// Generate this many inputs without running them (a replay's fast-forward).
        #[arg(long, default_value_t = 0)]
        skip: u64,
        /// Stop after generating this many inputs (a replay's limit).
        #[arg(long, default_value_t = u64::MAX)]
        generate_limit: u64,
        /// Write each input to this file before running it.
        #[arg(long)]
        record: Option<PathBuf>,
    },
}

/// The entry point of a fuzzing binary over `targets`.
pub fn main(targets: &[Target]) -> ExitCode {
    let cli = Cli::parse();
    let find = |name: &str| {
        targets
            .iter()
            .find(|t| t.name == name)
            .with_context(|| format!("no target {name:?}; `list` shows them"))
    };
    let result = match cli.command {
        Cmd::List => {
            for t in targets {
                println!("{:<12} {}", t.name, t.about);
            }
            Ok(true)
        }
        Cmd::Seeds { out } => write_seeds(targets, &out).map(|_| true),
        Cmd::Exec { target, files } => find(&target).and_then(|t| exec_files(t, &files)),
        Cmd::Run {
            targets: names,
            args,
        } => {
            let chosen: Result<Vec<&Target>> = if names.is_empty() {
                Ok(targets.iter().filter(|t| !t.self_check).collect())
            } else {
                names.iter().map(|n| find(n)).collect()
            };
            chosen.and_then(|chosen| supervise_all(&chosen, &args))
        }
        Cmd::Child {
            target,
            args,
            skip,
            generate_limit,
            record,
        } => find(&target).and_then(|t| {
            let replay = Replay {
                skip,
                generate_limit,
                record,
            };
            child(t, &args, &replay)
        }),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("pushgen-fuzz: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn write_seeds(targets: &[Target], out: &Path) -> Result<()> {
    for t in targets.iter().filter(|t| !t.self_check) {
        let dir = out.join(t.name);
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
        let seeds = (t.seeds)();
        for (name, bytes) in &seeds {
            std::fs::write(dir.join(name), bytes)?;
        }
        println!("{}: {} seeds in {}", t.name, seeds.len(), dir.display());
    }
    Ok(())
}

fn load_corpus(dir: &Path) -> Result<Vec<Vec<u8>>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("seed corpus {} (make it with `seeds`)", dir.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    // Sorted: the order of the seeds is part of what makes a run replayable.
    paths.sort();
    let corpus: Vec<Vec<u8>> = paths
        .iter()
        .map(std::fs::read)
        .collect::<std::io::Result<_>>()?;
    if corpus.is_empty() {
        bail!("seed corpus {} is empty", dir.display());
    }
    Ok(corpus)
}

/// The message of the last panic, recorded by the quiet hook [`execute`] installs.
static LAST_PANIC: Mutex<String> = Mutex::new(String::new());

fn install_quiet_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        let text = info.to_string();
        if let Ok(mut last) = LAST_PANIC.lock() {
            *last = text;
        }
    }));
}

/// Runs `target` on `input` under the allocation budget: `Err(reason)` if it crashed, else
/// the reader's error, if it refused the input.
fn execute(target: &Target, input: &[u8]) -> std::result::Result<Option<String>, String> {
    let live = ALLOCATOR.allocated();
    // Lowering the limit fails only when more is live than the new limit, which cannot be:
    // the budget is on top of what is live.
    let _ = ALLOCATOR.set_limit(live.saturating_add(allocation_budget(input.len())));
    let outcome = catch_unwind(AssertUnwindSafe(|| (target.run)(input)));
    let _ = ALLOCATOR.set_limit(usize::MAX);
    match outcome {
        Ok(Ok(())) => Ok(None),
        Ok(Err(e)) if e.trim().is_empty() => {
            Err("the reader refused it with an empty error".into())
        }
        Ok(Err(e)) => Ok(Some(e)),
        Err(_) => Err(format!(
            "panic: {}",
            LAST_PANIC.lock().map(|m| m.clone()).unwrap_or_default()
        )),
    }
}

fn save_crash(dir: &Path, target: &str, input: &[u8], reason: &str) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}", dir.display()))?;
    let digest = hex8(input);
    let path = dir.join(format!("{target}-{digest}"));
    std::fs::write(&path, input)?;
    std::fs::write(path.with_extension("txt"), format!("{reason}\n"))?;
    Ok(path)
}

fn hex8(input: &[u8]) -> String {
    Sha256::digest(input)[..8]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn exec_files(target: &Target, files: &[PathBuf]) -> Result<bool> {
    install_quiet_panic_hook();
    let mut ok = true;
    for f in files {
        let input = std::fs::read(f).with_context(|| format!("{}", f.display()))?;
        let t0 = Instant::now();
        match on_small_stack(|| execute(target, &input)) {
            Err(reason) => {
                println!("{}: CRASH: {reason}", f.display());
                ok = false;
            }
            Ok(error) => println!(
                "{}: ok in {:?}: {}",
                f.display(),
                t0.elapsed(),
                error.unwrap_or_else(|| "accepted".into())
            ),
        }
    }
    Ok(ok)
}

fn on_small_stack<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    std::thread::scope(|s| {
        std::thread::Builder::new()
            .stack_size(STACK_BYTES)
            .spawn_scoped(s, f)
            .expect("a thread starts")
            .join()
            .expect("the fuzzing thread does not panic outside catch_unwind")
    })
}

/// How often (in inputs) a child reports its position to the supervisor.
const PROGRESS_EVERY: u64 = 4096;

/// How a child replays part of an earlier run.
struct Replay {
    /// Inputs generated without running them: the ones the earlier run got through.
    skip: u64,
    /// Stop after generating this many.
    generate_limit: u64,
    /// Each input is written here before it runs.
    record: Option<PathBuf>,
}

/// The child: the fuzzing loop itself. Prints `progress I` lines (the first I generated
/// inputs ran without a crash) and a final `done EXECS SECONDS`; exits 1 after saving a
/// crashing input.
fn child(target: &Target, args: &RunArgs, replay: &Replay) -> Result<bool> {
    let corpus = load_corpus(&args.corpus.join(target.name))?;
    let record = replay
        .record
        .as_ref()
        .map(|p| std::fs::File::create(p).with_context(|| format!("{}", p.display())))
        .transpose()?;
    install_quiet_panic_hook();
    let max_len = 2 * corpus.iter().map(Vec::len).max().unwrap_or(0) + 4096;
    let t0 = Instant::now();
    let deadline = Duration::from_secs_f64(args.seconds.max(0.0));
    let outcome = on_small_stack(|| -> Result<Option<(Vec<u8>, String)>> {
        let mut stdout = std::io::stdout();
        let run = |input: &[u8]| -> Result<std::result::Result<(), String>> {
            if let Some(f) = &record {
                f.set_len(0)?;
                f.write_all_at(input, 0)?;
            }
            Ok(execute(target, input).map(|_| ()))
        };
        let mut execs = 0u64;
        for seed in &corpus {
            if let Err(reason) = run(seed)? {
                return Ok(Some((seed.clone(), format!("seed: {reason}"))));
            }
            execs += 1;
        }
        let mut mutator = Mutator::new(
            ChaCha8Rng::seed_from_u64(args.seed),
            target.dictionary,
            max_len,
        );
        let mut generated = 0u64;
        while execs < args.execs
            && generated < replay.generate_limit
            && (generated < replay.skip || t0.elapsed() < deadline)
        {
            let mut input = mutator.next_input(&corpus);
            if mutator.chance(0.9) {
                (target.fixup)(&mut input);
            }
            generated += 1;
            if generated <= replay.skip {
                continue;
            }
            if let Err(reason) = run(&input)? {
                return Ok(Some((input, reason)));
            }
            execs += 1;
            if generated.is_multiple_of(PROGRESS_EVERY) {
                writeln!(stdout, "progress {generated}")?;
                stdout.flush()?;
            }
        }
        writeln!(stdout, "done {execs} {:.3}", t0.elapsed().as_secs_f64())?;
        Ok(None)
    })?;
    match outcome {
        None => Ok(true),
        Some((input, reason)) => {
            let path = save_crash(&args.crashes, target.name, &input, &reason)?;
            eprintln!(
                "{}: CRASH: {reason}\n  input saved to {}",
                target.name,
                path.display()
            );
            Ok(false)
        }
    }
}

/// What one supervised run of a target came to.
struct Summary {
    execs: u64,
    seconds: f64,
    crashed: bool,
}

fn supervise_all(targets: &[&Target], args: &RunArgs) -> Result<bool> {
    let mut all_ok = true;
    let mut rows = Vec::new();
    for t in targets {
        let s = supervise(t, args)?;
        all_ok &= !s.crashed;
        rows.push((t.name, s));
    }
    println!("target        execs     seconds   execs/s   result");
    for (name, s) in rows {
        println!(
            "{name:<12} {:>9} {:>9.1} {:>9.0}   {}",
            s.execs,
            s.seconds,
            s.execs as f64 / s.seconds.max(1e-9),
            if s.crashed { "CRASH" } else { "ok" }
        );
    }
    Ok(all_ok)
}

fn child_command(target: &Target, args: &RunArgs) -> Result<Command> {
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.arg("child")
        .arg(target.name)
        .arg("--execs")
        .arg(args.execs.to_string())
        .arg("--seconds")
        .arg(args.seconds.to_string())
        .arg("--seed")
        .arg(args.seed.to_string())
        .arg("--corpus")
        .arg(&args.corpus)
        .arg("--crashes")
        .arg(&args.crashes)
        .stdout(Stdio::piped());
    Ok(cmd)
}

/// What a fuzzing child ended with: its exit status, the last `progress` count it printed,
/// and its `done` line's (executions, seconds), if it got that far.
type ChildEnd = (std::process::ExitStatus, u64, Option<(u64, f64)>);

/// Runs a child and returns how it ended.
fn run_child(mut cmd: Command) -> Result<ChildEnd> {
    let mut child = cmd.spawn().context("starting the fuzzing child")?;
    let stdout = child.stdout.take().expect("stdout is piped");
    let (mut progress, mut done) = (0u64, None);
    for line in BufReader::new(stdout).lines() {
        let line = line?;
        let mut words = line.split_whitespace();
        match (words.next(), words.next(), words.next()) {
            (Some("progress"), Some(n), _) => progress = n.parse().unwrap_or(progress),
            (Some("done"), Some(n), Some(s)) => done = Some((n.parse()?, s.parse()?)),
            _ => {}
        }
    }
    Ok((child.wait()?, progress, done))
}

fn supervise(target: &Target, args: &RunArgs) -> Result<Summary> {
    let t0 = Instant::now();
    let (status, progress, done) = run_child(child_command(target, args)?)?;
    if status.success() {
        let (execs, seconds) = done.context("the child exited 0 without its summary")?;
        return Ok(Summary {
            execs,
            seconds,
            crashed: false,
        });
    }
    let seconds = t0.elapsed().as_secs_f64();
    if status.code() == Some(1) {
        // The child caught the crash itself and saved the input.
        return Ok(Summary {
            execs: progress,
            seconds,
            crashed: true,
        });
    }
    // Killed by an abort (allocation over budget, stack overflow) or a signal: replay the same
    // inputs from the last reported position, recording each before it runs.
    eprintln!(
        "{}: the child died ({status}) after about {progress} inputs; replaying to find the input",
        target.name
    );
    std::fs::create_dir_all(&args.crashes)?;
    let record = args.crashes.join(format!("{}-replaying", target.name));
    // Every input generated after the last reported position runs (recorded) until the
    // abort comes again, within twice the reporting period.
    let mut replay = child_command(
        target,
        &RunArgs {
            execs: u64::MAX,
            seconds: 1e9,
            ..args.clone()
        },
    )?;
    replay
        .arg("--skip")
        .arg(progress.to_string())
        .arg("--generate-limit")
        .arg((progress + 2 * PROGRESS_EVERY).to_string())
        .arg("--record")
        .arg(&record)
        .stderr(Stdio::null());
    let (again, _, _) = run_child(replay)?;
    if again.success() || again.code() == Some(1) {
        eprintln!(
            "{}: the replay did not die the same way ({again}); nothing saved",
            target.name
        );
    } else {
        let input = std::fs::read(&record)?;
        let path = save_crash(
            &args.crashes,
            target.name,
            &input,
            &format!("the process died: {status} (allocation over budget or stack overflow)"),
        )?;
        std::fs::remove_file(&record)?;
        eprintln!(
            "{}: CRASH: the process died ({status})\n  input saved to {}",
            target.name,
            path.display()
        );
    }
    Ok(Summary {
        execs: progress,
        seconds,
        crashed: true,
    })
}
