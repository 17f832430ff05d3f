//! How the trainer's process keeps freed tensor memory: the glibc malloc settings that stop
//! it from returning the largest activations to the kernel after every step.
//!
//! A training step at batch 32 frees and reallocates tensors of up to 20 MB (the first
//! layer's activations and their gradients) several times. glibc's defaults hand such blocks
//! back to the kernel, as `mmap`s unmapped on free or by trimming the top of the heap, so
//! every step faults in and zeroes their pages again: on 2 cores that was 12,000 page faults
//! a step, 18% of the trainer's CPU time spent in the kernel, and 28% of its wall time
//! (BENCHMARKS.md, "The trainer's page faults"). Serving blocks up to 32 MiB from the heap
//! and trimming it only past 1 GiB of free top keeps those pages; the weights are the same
//! to the bit. One arena: the service trains on a blocking-pool thread, whose own arena
//! would be made of 64 MiB heaps that glibc maps and unmaps whole, with the same faults.
//!
//! libtorch allocates through glibc's `malloc`, and the workspace forbids `unsafe` (so no
//! `mallopt`): the settings are glibc tunables, which glibc reads only when a process starts.
//! [`restart_with_heap_settings`] therefore executes the trainer again, once, with them in
//! its environment. Programs the trainer starts get the environment it was started with
//! ([`with_inherited_heap_settings`]): the PyTorch of `bench --compare-python` runs as a user
//! would run it, not with settings it never asked for.

/// Where the restart keeps the `GLIBC_TUNABLES` the trainer was started with (empty: unset).
const INHERITED: &str = "PUSHGEN_INHERITED_GLIBC_TUNABLES";

/// The tunables: blocks up to 32 MiB (glibc's upper limit for this setting on 64-bit systems)
/// from the heap, the heap's top trimmed only past 1 GiB free, and every thread in the main
/// arena.
pub const HEAP_TUNABLES: &str = "glibc.malloc.mmap_threshold=33554432:\
    glibc.malloc.trim_threshold=1073741824:glibc.malloc.arena_max=1";

/// Replaces this process by the same program and arguments with [`HEAP_TUNABLES`] added to
/// `GLIBC_TUNABLES`, unless a malloc tunable is already set there (by that restart, or by
/// the user, whose settings win). Returns only when nothing was to be done, or when the
/// restart failed (the process then runs with glibc's defaults). Call it first in `main`. On
/// other C libraries it does nothing.
pub fn restart_with_heap_settings() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        let current = std::env::var("GLIBC_TUNABLES").unwrap_or_default();
        if current.contains("glibc.malloc.") {
            return;
        }
        let Ok(program) = std::env::current_exe() else {
            return;
        };
        let tunables = if current.is_empty() {
            HEAP_TUNABLES.to_string()
        } else {
            format!("{current}:{HEAP_TUNABLES}")
        };
        let mut args = std::env::args_os();
        let mut command = std::process::Command::new(program);
        if let Some(name) = args.next() {
            command.arg0(name);
        }
        // `exec` returns only if it failed; then run on as we are.
        let _failed = command
            .args(args)
            .env("GLIBC_TUNABLES", tunables)
            .env(INHERITED, current)
            .exec();
    }
}

/// `command` with the `GLIBC_TUNABLES` this process was started with, before
/// [`restart_with_heap_settings`] added its own (unchanged where no restart happened).
pub fn with_inherited_heap_settings(
    command: &mut std::process::Command,
) -> &mut std::process::Command {
    match std::env::var_os(INHERITED) {
        Some(inherited) if inherited.is_empty() => command.env_remove("GLIBC_TUNABLES"),
        Some(inherited) => command.env("GLIBC_TUNABLES", inherited),
        None => command,
    }
    .env_remove(INHERITED)
}
