//! The `sdvsearch` binary: parse arguments, run, map the outcome to an exit code.

use std::process::ExitCode;

fn main() -> ExitCode {
    sdvsearch::keep_freed_memory();
    sdvsearch::cli::main()
}

// Large tensors are allocated and freed every network step; mimalloc reuses them instead
// of returning each to the OS and faulting it back in (with `keep_freed_memory`).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
