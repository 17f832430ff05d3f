//! `pushgen-fuzz`: fuzzes the campaign spec (TOML and wire), shard, transition-table and
//! expert readers (see the library's docs; `pushgen-fuzz list`, `pushgen-fuzz run`).

mod targets;

fn main() -> std::process::ExitCode {
    pushgen_fuzz::main(&targets::all())
}
