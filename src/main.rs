//! The `vcdn` binary: parse arguments, run, turn any error into one line and an exit code.

use clap::Parser;

fn main() {
    let cli = vcdn::cli::Cli::parse();
    if let Err(err) = vcdn::cli::run(cli) {
        // `{:#}` prints the whole context chain on one line.
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
