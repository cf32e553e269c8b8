//! The `calc` command line. The only place in calc that prints or chooses
//! an exit code (see docs/cli.md).

mod cli;

fn main() {
    std::process::exit(cli::main());
}
