//! `pushgen`: the command line of pushgen. For now, the tools for exploring the pushing world:
//! one push (`push`), pictures (`render`) and benchmarks (`bench sim`).

mod bench;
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
    }
}
