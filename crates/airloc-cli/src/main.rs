//! `airloc`: a thin command line over the AirLoc crates.

mod bench;
mod dataset;
mod device;
mod extract;
mod json;
mod quickstart;
mod reloc;
mod serve;
mod soak;
mod study;
mod train;

use airloc_model::Checkpoint;
use std::path::PathBuf;
use std::process::ExitCode;

/// Tensors come and go in large buffers: mimalloc keeps their pages for reuse where glibc's
/// malloc unmaps them and faults fresh zeroed pages in on the next step.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc 3 (libmimalloc-sys 0.1.49, pinned): the 16th option.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never hand freed pages back to the OS: a training step frees and reallocates the same large
/// buffers, and returning them costs a page fault and a zero-fill per page on the next step (the
/// process keeps its high-water mark instead, as glibc's would with trimming off).
fn keep_freed_pages() {
    // SAFETY: sets a process-wide option of the allocator; mimalloc allows it at any time.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

use airloc_model::state::StateDict;
use airloc_model::{Gcn, Geometry, NetVlad, parity};
use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "airloc",
    version,
    about = "AirLoc: object-based indoor relocalization"
)]
struct Cli {
    /// Where tensors live: flex (default), ndarray or wgpu (in a build with `--features ndarray` or `--features wgpu`).
    #[arg(long, global = true, value_enum, default_value_t = device::Backend::Flex)]
    device: device::Backend,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Compare this build against the release's outputs in a parity fixture folder.
    Parity {
        /// The fixture folder (default: $AIRLOC_PARITY_FIXTURES, else the repository's
        /// tests/fixtures/parity).
        #[arg(long)]
        fixtures: Option<PathBuf>,
        #[command(flatten)]
        json: json::JsonArg,
    },
    /// Inspect and convert checkpoints.
    #[command(subcommand)]
    Checkpoint(CheckpointCommand),
    /// Generate, import and describe datasets.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Build and inspect room databases.
    #[command(subcommand)]
    Db(reloc::DbCommand),
    /// Relocalize one query (an image or a pair) against a saved database.
    Locate(reloc::LocateArgs),
    /// SuperPoint keypoints of a folder of photos, written as the release's `points/<id>.pkl`.
    Extract(extract::ExtractArgs),
    /// Evaluate methods on a dataset: the paper's Tables I, II, III, V and VI.
    Eval(reloc::EvalArgs),
    /// Train the geometry module with the room-matching loss (`airloc train objects`: an object
    /// encoder with the object-matching loss).
    Train(train::TrainCommand),
    /// Initialise NetVLAD without the release's weights.
    #[command(subcommand)]
    Netvlad(train::NetvladCommand),
    /// From nothing to the paper's tables on the synthetic world: generate, k-means NetVLAD,
    /// train the object encoders and the geometry module, evaluate every method.
    Quickstart(quickstart::QuickstartArgs),
    /// Repeat a measurement over seeds: `study geometry`, geometry's gain over world seeds x
    /// training seeds against the shuffled null and the ceiling.
    #[command(subcommand)]
    Study(study::StudyCommand),
    /// Serve relocalization over HTTP: databases and weights loaded once, queries batched,
    /// rooms given images or deleted while it runs (a build with `--features serve`).
    Serve(serve::ServeArgs),
    /// Time every stage (NetVLAD, geometry, locate at 20 / 100 / 1,000 rooms, a training step,
    /// a SuperPoint frame) and print a table.
    Bench(bench::BenchArgs),
    /// Print this command line's reference (every subcommand's help) as Markdown; docs/CLI.md
    /// is its output, and a test keeps the two equal.
    #[command(hide = true)]
    CliReference,
}

#[derive(Subcommand)]
enum CheckpointCommand {
    /// List the tensors and metadata of a .pth, .safetensors or .bpk file.
    Info {
        file: PathBuf,
        #[command(flatten)]
        json: json::JsonArg,
    },
    /// Convert a checkpoint (the release's .pth or ours) to .bpk, .safetensors or a PyTorch
    /// .pth with the release's key names.
    Convert {
        /// Which module the file holds.
        #[arg(long, value_enum)]
        kind: Kind,
        /// Input checkpoint.
        input: PathBuf,
        /// Output file.
        output: PathBuf,
        /// The output's format (default: from its extension). `pth` is the zip archive
        /// `torch.save` writes, which the release's scripts `torch.load`.
        #[arg(long, value_enum)]
        to: Option<To>,
        /// Prefix every key with `module.`, as the release's `DataParallel` models expect.
        #[arg(long)]
        data_parallel: bool,
    },
}

/// A checkpoint format to write.
#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum To {
    Bpk,
    Safetensors,
    Pth,
}

#[derive(Clone, Copy, ValueEnum)]
enum Kind {
    Netvlad,
    Geometry,
    Gcn,
}

fn run(cli: Cli) -> Result<()> {
    let backend = cli.device;
    let device = &backend.device()?;
    match cli.command {
        Command::Dataset(cmd) => dataset::run(cmd)?,
        Command::Db(cmd) => reloc::run_db(cmd, device)?,
        Command::Locate(args) => reloc::run_locate(args, device)?,
        Command::Extract(args) => extract::run(args, device)?,
        Command::Eval(args) => reloc::run_eval(args, device)?,
        Command::Train(args) => train::run(args, device)?,
        Command::Netvlad(cmd) => train::run_netvlad(cmd, device)?,
        Command::Quickstart(args) => quickstart::run(args, device)?,
        Command::Study(cmd) => study::run(cmd, device)?,
        Command::Serve(args) => serve::run(args, device)?,
        Command::Bench(args) => match args.command {
            Some(bench::BenchCommand::Serve(a)) => serve::bench(a, backend.name(), device)?,
            Some(bench::BenchCommand::Soak(a)) => soak::run(a, backend.name(), device)?,
            None => bench::run(args, backend.name(), device)?,
        },
        Command::CliReference => print!("{}", cli_reference()),
        Command::Parity { fixtures, json } => {
            let dir = fixtures.unwrap_or_else(airloc_data::fixtures::parity);
            let mut checks = parity::all(&dir, device)
                .with_context(|| format!("parity against {}", dir.display()))?;
            let image = airloc_data::photo::read_grey(&dir.join("superpoint_image.png"))?;
            // Both engines where the host one runs (the default there), burn's elsewhere.
            let engines = airloc_model::Engine::available(device);
            let t = parity::Tolerances::for_device(device);
            for engine in engines {
                checks.extend(
                    parity::superpoint(
                        &dir,
                        &image.pixels,
                        [image.height, image.width],
                        device,
                        airloc_model::superpoint::DescriptorPath::Sparse,
                        engine,
                        t,
                    )
                    .with_context(|| {
                        format!(
                            "SuperPoint parity ({engine:?} engine) against {}",
                            dir.display()
                        )
                    })?,
                );
            }
            json::say!(
                json,
                "{:<44} {:>12} {:>10}  result",
                "check",
                "max error",
                "tolerance"
            );
            for c in &checks {
                let verdict = if c.passed() { "ok" } else { "FAILED" };
                json::say!(
                    json,
                    "{:<44} {:>12.3e} {:>10.0e}  {verdict}",
                    c.name,
                    c.max_error,
                    c.tolerance
                );
            }
            json.write(
                &checks
                    .iter()
                    .map(|c| {
                        serde_json::json!({
                            "check": c.name, "max_error": c.max_error,
                            "tolerance": c.tolerance, "passed": c.passed()
                        })
                    })
                    .collect::<Vec<_>>(),
            )?;
            if checks.iter().any(|c| !c.passed()) {
                bail!("parity failed");
            }
        }
        Command::Checkpoint(CheckpointCommand::Info { file, json }) => {
            let s = StateDict::load(&file)?;
            for (k, v) in &s.metadata {
                json::say!(json, "# {k} = {v}");
            }
            for (k, e) in &s.tensors {
                json::say!(json, "{k}\t{:?}", e.shape);
            }
            let values: usize = s.tensors.values().map(|e| e.data.len()).sum();
            json::say!(json, "{} tensors, {values} values", s.tensors.len());
            let shapes: std::collections::BTreeMap<&String, &Vec<usize>> =
                s.tensors.iter().map(|(k, e)| (k, &e.shape)).collect();
            json.write(&serde_json::json!({
                "metadata": s.metadata, "tensors": shapes, "values": values
            }))?;
        }
        Command::Checkpoint(CheckpointCommand::Convert {
            kind,
            input,
            output,
            to,
            data_parallel,
        }) => {
            let mut state = match kind {
                Kind::Netvlad => NetVlad::load(&input, device)?.tagged_state(),
                Kind::Geometry => Geometry::load(&input, device)?.tagged_state(),
                Kind::Gcn => Gcn::load(&input, device)?.tagged_state(),
            };
            let to = match (to, output.extension().and_then(|e| e.to_str())) {
                (Some(t), _) => t,
                (None, Some("pth" | "pt")) => To::Pth,
                (None, Some("safetensors")) => To::Safetensors,
                (None, Some("bpk") | None) => To::Bpk,
                (None, Some(other)) => bail!(
                    "{}: unknown extension `.{other}`: give --to bpk, safetensors or pth",
                    output.display()
                ),
            };
            let prefix = if data_parallel { "module." } else { "" };
            match to {
                To::Pth => state.save_pth(&output, prefix)?,
                To::Safetensors | To::Bpk => {
                    state.tensors = std::mem::take(&mut state.tensors)
                        .into_iter()
                        .map(|(k, e)| (format!("{prefix}{k}"), e))
                        .collect();
                    if to == To::Bpk {
                        state.save_burnpack(&output)?
                    } else {
                        state.save_safetensors(&output)?
                    }
                }
            }
            println!("wrote {}", output.display());
        }
    }
    Ok(())
}

/// Every visible subcommand's long help, depth first, as Markdown.
fn cli_reference() -> String {
    fn walk(cmd: &mut clap::Command, path: &str, out: &mut String) {
        let help = cmd.render_long_help().to_string();
        out.push_str(&format!(
            "## `{path}`\n\n```text\n{}\n```\n\n",
            help.trim_end()
        ));
        let names: Vec<String> = cmd
            .get_subcommands()
            .filter(|c| !c.is_hide_set() && c.get_name() != "help")
            .map(|c| c.get_name().to_string())
            .collect();
        for name in names {
            if let Some(sub) = cmd.find_subcommand_mut(&name) {
                walk(sub, &format!("{path} {name}"), out);
            }
        }
    }
    let mut out = String::from(
        "# `airloc` command reference\n\nGenerated by `airloc cli-reference > docs/CLI.md`; \
         the test `cli_reference_is_current` fails when this file and the binary disagree.\n\n",
    );
    let mut cmd = <Cli as clap::CommandFactory>::command();
    cmd.build();
    walk(&mut cmd, "airloc", &mut out);
    out
}

/// `e` and its causes, each said once: a cause whose message the text already holds (an error
/// that prints its own source) is not repeated.
fn error_message(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !out.contains(&text) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&text);
        }
    }
    out
}

fn main() -> ExitCode {
    keep_freed_pages();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_message(&e));
            ExitCode::FAILURE
        }
    }
}
