//! `pushgen`: the command line of pushgen: the service (`up`, `run`, `submit`, `watch`,
//! `status`, `report`, `cancel`), exploring the pushing world (`push`, `render`), building MDP
//! experts (`expert build`), evaluating policies (`eval`), benchmarks (`bench`).

mod bench;
mod client;
mod eval;
mod expert;
mod launcher;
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
    /// Start a coordinator, workers and trainers as local processes (until Ctrl-C).
    Up(launcher::UpArgs),
    /// Up + submit + watch + report in one: the README's main job.
    Run(launcher::RunArgs),
    /// Submit a campaign (prints its id).
    Submit(client::SubmitArgs),
    /// Follow a campaign with a progress bar per stage until it ends.
    Watch(client::CampaignArgs),
    /// Show one campaign or all of them.
    Status(client::StatusArgs),
    /// Print a campaign's Table I report.
    Report(client::CampaignArgs),
    /// Cancel a campaign.
    Cancel(client::CampaignArgs),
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
    /// Internal: how `up` starts a child, so that it dies with the launcher.
    #[command(name = "__exec-child", hide = true)]
    ExecChild(launcher::ExecChildArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Up(a) => launcher::on_launcher_runtime(launcher::up(a)),
        Command::Run(a) => launcher::on_launcher_runtime(launcher::run(a)),
        Command::ExecChild(a) => launcher::exec_child(a),
        Command::Submit(a) => service(client::submit(a)),
        Command::Watch(a) => service(client::watch(a)),
        Command::Status(a) => service(client::status(a)),
        Command::Report(a) => service(client::report(a)),
        Command::Cancel(a) => service(client::cancel(a)),
        Command::Push(a) => push::run(a),
        Command::Render(a) => render::run(a),
        Command::Bench(b) => bench::run(b),
        Command::Expert(e) => expert::run(e),
        Command::Eval(a) => eval::run(a),
    }
}

/// Runs a service command on a tokio runtime.
fn service(f: impl std::future::Future<Output = anyhow::Result<()>>) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(f)
}
