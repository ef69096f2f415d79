//! The sgwam command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::WgpuBackend;
use sgwam::backend::{Backend, BackendKind};

#[derive(Parser)]
#[command(name = "sgwam", version, about = "SG-WAM inference engine: a world-action model for robot manipulation on wgpu")]
struct Cli {
    /// GPU adapter by index or name substring (see `sgwam devices`); also SGWAM_DEVICE.
    #[arg(long, global = true)]
    device: Option<String>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// List GPU adapters with backend, type, features, key limits and chosen kernel variants.
    Devices,
    /// Run one component on a golden file's inputs and print each output's error.
    Verify {
        #[arg(long)]
        component: String,
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        golden: PathBuf,
        #[arg(long, default_value = "wgpu")]
        backend: BackendKind,
        /// Max-norm relative tolerance (default: cpu 1e-4, wgpu 1e-3).
        #[arg(long)]
        tol: Option<f64>,
    },
}

fn backend(kind: BackendKind, device: Option<&str>) -> sgwam::Result<Box<dyn Backend>> {
    Ok(match kind {
        BackendKind::Cpu => Box::new(CpuBackend),
        BackendKind::Wgpu => Box::new(WgpuBackend::open(device)?),
    })
}

fn devices() -> sgwam::Result<()> {
    let list = sgwam::backend::wgpu::device::list_adapters();
    if list.is_empty() {
        println!("no GPU adapters found (on CPU-only Linux: apt-get install -y mesa-vulkan-drivers libvulkan1)");
        return Ok(());
    }
    for a in &list {
        println!("[{}] {} ({}, {})", a.index, a.name, a.backend, a.device_type);
        println!("    driver: {}", a.driver.trim());
        println!("    features: {}", if a.features.is_empty() { "none".to_string() } else { a.features.join(", ") });
        println!(
            "    limits: max storage binding {} MiB, max buffer {} MiB, workgroup {} invocations / {} KiB shared, {} groups per dim",
            a.max_storage_binding >> 20,
            a.max_buffer >> 20,
            a.max_workgroup_invocations,
            a.max_workgroup_storage >> 10,
            a.max_workgroups_per_dim
        );
        println!("    subgroup size: {}..{}", a.subgroup_size.0, a.subgroup_size.1);
        let feats = if a.features.contains(&"SUBGROUP") { wgpu::Features::SUBGROUP } else { wgpu::Features::empty() }
            | if a.features.contains(&"SHADER_F16") { wgpu::Features::SHADER_F16 } else { wgpu::Features::empty() };
        println!("    kernel variants: {}", sgwam::backend::wgpu::Variants::choose(a, feats).describe());
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Devices => devices(),
        Cmd::Verify { component, checkpoint, golden, backend: kind, tol } => (|| {
            let be = backend(kind, cli.device.as_deref())?;
            let report = sgwam::verify::verify(&component, &checkpoint, &golden, be.as_ref(), tol)?;
            report.print();
            if !report.passed() {
                return Err(sgwam::Error::Input(format!(
                    "{component}: max relative error {:.3e} above tolerance {:.0e}",
                    report.max_rel(),
                    report.tol
                )));
            }
            Ok(())
        })(),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sgwam: {e}");
            ExitCode::FAILURE
        }
    }
}
