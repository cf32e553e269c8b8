//! The `calc` command line. The only place in calc that prints or chooses
//! an exit code (see docs/cli.md).

mod cli;

/// mimalloc: Monte Carlo trials allocate and free many small vectors
/// (rows, factors, reports), which it serves faster than the system
/// allocator (docs/performance.md).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    std::process::exit(cli::main());
}
