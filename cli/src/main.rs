//! `pushgen`: the command line of pushgen: exploring the pushing world (`push`, `render`),
//! building MDP experts (`expert build`), evaluating policies (`eval`), benchmarks (`bench`).

mod bench;
mod eval;
mod expert;
mod push;
mod render;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "pushgen",
    version,
    about = "Robot-pushing data generation (See to Act)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate one push and print the cuboid's pose before and after.
    Push(push::PushArgs),
    /// Write PNG pictures of a scene: a top view and the two observation channels.
    Render(render::RenderArgs),
    /// Build MDP experts.
    #[command(subcommand)]
    Expert(expert::ExpertCommand),
    /// Evaluate a policy in closed loop on one cuboid size (a row of Table I).
    Eval(eval::EvalArgs),
    /// Measure throughput.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Push(a) => push::run(a),
        Command::Render(a) => render::run(a),
        Command::Bench(b) => bench::run(b),
        Command::Expert(e) => expert::run(e),
        Command::Eval(a) => eval::run(a),
    }
}
