//! The `mbmpc` binary: thin; parses the command line and calls the library.
use clap::Parser;

fn main() {
    let cli = mbmpc::cli::Cli::parse();
    if let Err(e) = mbmpc::cli::main_result(cli) {
        eprintln!("mbmpc: error: {}", mbmpc::cli::error_chain(&e));
        std::process::exit(1);
    }
}
