//! weights_tool: builds and inspects sgwam model bundles (docs/bundle.md).
//!
//! * `init`    — a random-init bundle of a preset (tiny / small / sgwam-2b) or of a spec file.
//! * `convert` — a bundle assembled from upstream checkpoints (Qwen3.5, T5, LTX-Video
//!   transformer and VAE) plus the SG-WAM heads, streamed tensor by tensor.
//! * `inspect` — components, parameter counts, dtypes and files of a bundle.

mod convert;
mod init;
mod inspect;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "weights_tool", version, about = "Build and inspect sgwam model bundles")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write a random-init bundle (plausible scales per parameter name; see docs/bundle.md).
    Init(init::Args),
    /// Assemble a bundle from upstream checkpoint directories and the SG-WAM heads file.
    Convert(convert::Args),
    /// Print a bundle's components, parameter counts, dtypes and files.
    Inspect(inspect::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Init(a) => init::run(a),
        Cmd::Convert(a) => convert::run(a),
        Cmd::Inspect(a) => inspect::run(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("weights_tool: {e}");
            ExitCode::FAILURE
        }
    }
}
