//! `airloc`: a thin command line over the AirLoc crates.

mod bench;
mod buildings;
mod dataset;
mod device;
mod extract;
mod help;
mod json;
mod log;
mod machine;
mod quickstart;
mod reloc;
mod serve;
mod soak;
mod study;
mod train;
mod values;

use airloc_model::Checkpoint;
use std::path::PathBuf;
use std::process::ExitCode;

/// Tensors come and go in large buffers: mimalloc keeps their pages for reuse where glibc's
/// malloc unmaps them and faults fresh zeroed pages in on the next step.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc 3 (libmimalloc-sys 0.1.49, pinned): the 16th option.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// How long freed pages stay with the process before mimalloc hands them back: a training step
/// frees and reallocates the same large buffers within milliseconds, and returning them would
/// cost a page fault and a zero-fill per page on the next step; what stays free longer (a
/// building evaluated, a training run's data) goes back, so the resident set follows what is in
/// use rather than its high-water mark.
const PURGE_DELAY_MS: std::os::raw::c_long = 1000;

fn keep_freed_pages() {
    // SAFETY: sets a process-wide option of the allocator; mimalloc allows it at any time.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS) };
}

use airloc_model::state::StateDict;
use airloc_model::{Gcn, Geometry, NetVlad, parity};
use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "airloc",
    version,
    long_version = long_version(),
    about = "AirLoc: object-based indoor relocalization"
)]
struct Cli {
    /// Where tensors live: flex (default), ndarray or wgpu (in a build with `--features ndarray` or `--features wgpu`).
    #[arg(long, global = true, value_enum, default_value_t = device::Backend::Flex)]
    device: device::Backend,
    /// Errors only on stderr: no progress bars, no log lines, no status lines ("wrote ...",
    /// "evaluated in ..."); results still go to stdout.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    quiet: bool,
    /// More log lines: -v debug, -vv trace. RUST_LOG (e.g. `RUST_LOG=airloc_serve=debug`)
    /// replaces both.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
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
    /// Fit how sure each method's answers are on validation buildings: the confidence and the
    /// `room` / `unknown` verdict that locate, eval and serve then report.
    Calibrate(reloc::CalibrateArgs),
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
    /// The JSON body of the service's `POST /v1/locate` for a query in the release's files (a
    /// keypoints file and its mask; twice for a pair), for curl or any client.
    Request(serve::RequestArgs),
    /// Time every stage (NetVLAD, geometry, locate at 20 / 100 / 1,000 rooms, a training step,
    /// a SuperPoint frame) and print a table.
    Bench(bench::BenchArgs),
    /// Print the completions of a shell for `airloc` (bash: `airloc completions bash >
    /// ~/.local/share/bash-completion/completions/airloc`).
    Completions {
        /// The shell.
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Print the man page (roff): `airloc man > ~/.local/share/man/man1/airloc.1`.
    Man,
    /// Print this command line's reference (every subcommand's help) as Markdown; docs/CLI.md
    /// is its output, and a test keeps the two equal.
    #[command(hide = true)]
    CliReference,
}

#[derive(Subcommand)]
enum CheckpointCommand {
    /// List the tensors and metadata of a .pth, .safetensors or .bpk file.
    Info {
        /// The checkpoint file.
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
        Command::Calibrate(args) => reloc::run_calibrate(args, device)?,
        Command::Train(args) => train::run(args, device)?,
        Command::Netvlad(cmd) => train::run_netvlad(cmd, device)?,
        Command::Quickstart(args) => quickstart::run(args, device)?,
        Command::Study(cmd) => study::run(cmd, device)?,
        Command::Serve(args) => serve::run(args, device)?,
        Command::Request(args) => serve::request(args)?,
        // The service's benches start `airloc serve --device <flag>`; their reports name the
        // device as `device_name` does.
        Command::Bench(args) => match args.command {
            Some(bench::BenchCommand::Serve(a)) => serve::bench(a, backend.name(), device)?,
            Some(bench::BenchCommand::Soak(a)) => soak::run(a, backend.name(), device)?,
            None => bench::run(args, &airloc_model::device_name(device), device)?,
        },
        Command::CliReference => print!("{}", cli_reference()),
        Command::Completions { shell } => {
            let mut cmd = help::command();
            clap_complete::generate(shell, &mut cmd, "airloc", &mut std::io::stdout());
        }
        Command::Man => {
            clap_mangen::Man::new(help::command())
                .render(&mut std::io::stdout())
                .context("writing the man page")?;
        }
        Command::Parity { fixtures, json } => run_parity(fixtures, &json, device)?,
        Command::Checkpoint(CheckpointCommand::Info { file, json }) => {
            checkpoint_info(&file, &json)?
        }
        Command::Checkpoint(CheckpointCommand::Convert {
            kind,
            input,
            output,
            to,
            data_parallel,
        }) => checkpoint_convert(kind, &input, &output, to, data_parallel, device)?,
    }
    Ok(())
}

/// `airloc parity`: every check against the release's outputs in `fixtures` (default: the
/// repository's), SuperPoint on both engines where the host one runs; fails if one fails.
fn run_parity(
    fixtures: Option<PathBuf>,
    json: &json::JsonArg,
    device: &airloc_model::Device,
) -> Result<()> {
    let dir = fixtures.unwrap_or_else(parity::default_fixtures);
    let mut checks =
        parity::all(&dir, device).with_context(|| format!("parity against {}", dir.display()))?;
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
    let width = checks
        .iter()
        .map(|c| c.name.chars().count())
        .max()
        .unwrap_or(0)
        .max(44);
    json::say!(
        json,
        "{:<width$} {:>12} {:>10}  result",
        "check",
        "max error",
        "tolerance"
    );
    for c in &checks {
        let verdict = if c.passed() { "ok" } else { "FAILED" };
        json::say!(
            json,
            "{:<width$} {:>12.3e} {:>10.0e}  {verdict}",
            c.name,
            c.max_error,
            c.tolerance
        );
    }
    let rows: Vec<_> = checks
        .iter()
        .map(|c| {
            serde_json::json!({
                "check": c.name, "max_error": c.max_error,
                "tolerance": c.tolerance, "passed": c.passed()
            })
        })
        .collect();
    json.write(&serde_json::json!({ "checks": rows }))?;
    if checks.iter().any(|c| !c.passed()) {
        bail!("parity failed");
    }
    Ok(())
}

/// `airloc checkpoint info`: a checkpoint's metadata and tensors.
fn checkpoint_info(file: &std::path::Path, json: &json::JsonArg) -> Result<()> {
    let s = StateDict::load(file)?;
    let kind = airloc_model::checkpoint::recognised(&s);
    let how = match s.metadata.contains_key(airloc_model::checkpoint::KIND_KEY) {
        true => "tagged",
        false => "by its keys",
    };
    json::say!(json, "kind: {} ({how})", kind.unwrap_or("not recognised"));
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
        "kind": kind, "metadata": s.metadata, "tensors": shapes, "values": values
    }))?;
    Ok(())
}

/// `airloc checkpoint convert`: a checkpoint of `kind` written as `.bpk`, `.safetensors` or
/// the release's `.pth`.
fn checkpoint_convert(
    kind: Kind,
    input: &std::path::Path,
    output: &std::path::Path,
    to: Option<To>,
    data_parallel: bool,
    device: &airloc_model::Device,
) -> Result<()> {
    let mut state = match kind {
        Kind::Netvlad => NetVlad::load(input, device)?.tagged_state(),
        Kind::Geometry => Geometry::load(input, device)?.tagged_state(),
        Kind::Gcn => Gcn::load(input, device)?.tagged_state(),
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
        To::Pth => state.save_pth(output, prefix)?,
        To::Safetensors | To::Bpk => {
            state.tensors = std::mem::take(&mut state.tensors)
                .into_iter()
                .map(|(k, e)| (format!("{prefix}{k}"), e))
                .collect();
            if to == To::Bpk {
                state.save_burnpack(output)?
            } else {
                state.save_safetensors(output)?
            }
        }
    }
    log::status!("wrote {}", output.display());
    Ok(())
}

/// `airloc --version`: the version, the cargo features built in, the devices they give, and
/// the SIMD the CPU offers gemm's kernels (they differ in the last bits of results).
fn long_version() -> &'static str {
    let features: Vec<String> = [
        ("serve", cfg!(feature = "serve")),
        ("wgpu", cfg!(feature = "wgpu")),
        ("ndarray", cfg!(feature = "ndarray")),
    ]
    .iter()
    .map(|(f, on)| format!("{f} {}", if *on { "on" } else { "off" }))
    .collect();
    let mut devices = vec!["flex (CPU, the default)"];
    if cfg!(feature = "ndarray") {
        devices.push("ndarray (CPU)");
    }
    if cfg!(feature = "wgpu") {
        devices.push("wgpu");
    }
    let simd = machine::simd();
    let text = format!(
        "{}\nfeatures: {}\ndevices: {}\nthis CPU: {simd}",
        env!("CARGO_PKG_VERSION"),
        features.join(", "),
        devices.join(", ")
    );
    Box::leak(text.into_boxed_str())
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
    let mut cmd = help::reference();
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

/// A mistake in the command line that clap's own checks cannot see (flags that must pair up):
/// reported as clap reports its own, with exit status 2.
#[derive(Debug)]
pub(crate) struct Usage(pub String);

impl std::fmt::Display for Usage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Usage {}

/// Output cut short by its reader (`| head`) ends the process quietly, as for other Unix tools,
/// where Rust's default turns it into a panic. Not for the service: a client that goes away must
/// not end it (sockets report the broken pipe as an error there).
fn quiet_broken_pipe() {
    #[cfg(unix)]
    // SAFETY: restores the default disposition of one signal before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    keep_freed_pages();
    let matches = help::command().get_matches();
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let service = matches!(cli.command, Command::Serve(_));
    log::init(cli.quiet, cli.verbose, service);
    // `bench serve` and `bench soak` talk to a service over sockets: as the service, they keep
    // Rust's default. The stages' table is printed like any other command's.
    let sockets = match &cli.command {
        Command::Serve(_) => true,
        Command::Bench(b) => b.command.is_some(),
        _ => false,
    };
    if !sockets {
        quiet_broken_pipe();
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<Usage>().is_some() => usage_error(&matches, &e.to_string()),
        Err(e) => {
            eprintln!("error: {}", error_message(&e));
            ExitCode::FAILURE
        }
    }
}

/// A usage mistake clap could not see, exit 2 with the usage of the subcommand it was made in.
fn usage_error(matches: &clap::ArgMatches, message: &str) -> ! {
    let mut cmd = help::command();
    cmd.build();
    let mut m = matches;
    while let Some((name, sub)) = m.subcommand() {
        match cmd.find_subcommand(name) {
            Some(c) => cmd = c.clone(),
            None => break,
        }
        m = sub;
    }
    cmd.error(clap::error::ErrorKind::ArgumentConflict, message)
        .exit()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every visible argument of every subcommand, with the path that reaches it.
    fn arguments() -> Vec<(String, clap::Arg)> {
        fn walk(cmd: &clap::Command, path: &str, out: &mut Vec<(String, clap::Arg)>) {
            for a in cmd.get_arguments() {
                if !a.is_hide_set() {
                    out.push((path.to_string(), a.clone()));
                }
            }
            for sub in cmd.get_subcommands().filter(|c| !c.is_hide_set()) {
                walk(sub, &format!("{path} {}", sub.get_name()), out);
            }
        }
        let mut cmd = <Cli as clap::CommandFactory>::command();
        cmd.build();
        let mut out = Vec::new();
        walk(&cmd, "airloc", &mut out);
        out
    }

    #[test]
    fn every_option_has_help() {
        let missing: Vec<String> = arguments()
            .into_iter()
            .filter(|(_, a)| a.get_help().is_none() && a.get_long_help().is_none())
            .map(|(p, a)| format!("{p} --{}", a.get_long().unwrap_or(a.get_id().as_str())))
            .collect();
        assert!(missing.is_empty(), "options without help: {missing:#?}");
    }

    /// Every number option of every command refuses NaN, infinities and numbers out of its
    /// range as it is parsed (exit 2, before any work); a count of rooms to print is at least 1.
    #[test]
    fn every_number_option_is_finite_and_in_range() {
        use std::any::TypeId;
        fn walk(
            cmd: &clap::Command,
            path: &mut Vec<String>,
            found: &mut Vec<(Vec<String>, String)>,
        ) {
            for a in cmd.get_arguments() {
                let t = a.get_value_parser().type_id();
                let float = t == TypeId::of::<f32>() || t == TypeId::of::<f64>();
                if let (true, Some(long)) = (float, a.get_long()) {
                    found.push((path.clone(), long.to_string()));
                }
            }
            for sub in cmd.get_subcommands() {
                path.push(sub.get_name().to_string());
                walk(sub, path, found);
                path.pop();
            }
        }
        let mut found = Vec::new();
        walk(
            &<Cli as clap::CommandFactory>::command(),
            &mut Vec::new(),
            &mut found,
        );
        assert!(found.len() >= 15, "number options found: {found:?}");
        let kind = |words: Vec<String>| {
            Cli::try_parse_from(std::iter::once("airloc".to_string()).chain(words))
                .err()
                .map(|e| e.kind())
        };
        for (path, long) in &found {
            for bad in ["nan", "NaN", "inf", "-inf", "-1", "1e999"] {
                let mut words = path.clone();
                words.extend([format!("--{long}"), bad.to_string()]);
                assert_eq!(
                    kind(words),
                    Some(clap::error::ErrorKind::ValueValidation),
                    "airloc {} --{long} {bad}",
                    path.join(" ")
                );
            }
        }
        for path in [&["locate"][..], &["serve"], &["request"]] {
            let mut words: Vec<String> = path.iter().map(|w| w.to_string()).collect();
            words.extend(["--top".to_string(), "0".to_string()]);
            assert_eq!(
                kind(words),
                Some(clap::error::ErrorKind::ValueValidation),
                "airloc {} --top 0",
                path.join(" ")
            );
        }
    }

    /// One name per concept: the names from before 0.1.0 are usage mistakes, not aliases.
    #[test]
    fn one_name_per_concept() {
        let parse = |args: &[&str]| {
            Cli::try_parse_from(std::iter::once("airloc").chain(args.iter().copied()))
                .map_err(|e| e.kind())
        };
        let locate = ["locate", "--db", "B", "--netvlad", "N", "--points", "p"];
        for (former, now) in [
            (
                &["eval", "--data", "D", "--netvlad", "N", "--scenes", "a"][..],
                &["eval", "--data", "D", "--netvlad", "N", "--building", "a"][..],
            ),
            (
                &[
                    "eval",
                    "--data",
                    "D",
                    "--netvlad",
                    "N",
                    "--methods",
                    "airloc",
                ],
                &[
                    "eval",
                    "--data",
                    "D",
                    "--netvlad",
                    "N",
                    "--method",
                    "airloc",
                ],
            ),
            (
                &[&locate[..], &["--seg", "m"]].concat(),
                &[&locate[..], &["--mask", "m"]].concat(),
            ),
            (
                &[&locate[..], &["--mask", "m", "--scene", "s"]].concat(),
                &[&locate[..], &["--mask", "m", "--building", "s"]].concat(),
            ),
            (
                &["extract", "--images", "I", "--weights", "W"],
                &["extract", "--image", "I", "--superpoint", "W"],
            ),
            (
                &["train", "--data", "D", "--scenes", "a", "--val-scenes", "b"],
                &[
                    "train",
                    "--data",
                    "D",
                    "--building",
                    "a",
                    "--val-building",
                    "b",
                ],
            ),
            (&["--device", "cpu", "man"], &["--device", "flex", "man"]),
        ] {
            assert!(parse(now).is_ok(), "{now:?}: {:?}", parse(now).err());
            assert!(
                matches!(
                    parse(former),
                    Err(clap::error::ErrorKind::UnknownArgument
                        | clap::error::ErrorKind::InvalidValue)
                ),
                "{former:?} parsed: {:?}",
                parse(former).err()
            );
        }
        // A name and the split at once is a usage mistake.
        assert!(
            parse(&[
                "eval",
                "--data",
                "D",
                "--netvlad",
                "N",
                "--building",
                "a",
                "--split",
                "test"
            ])
            .is_err()
        );
    }

    /// Every option that writes checks its path as it is parsed, before any work (exit 2): a
    /// path under a file is refused, as is a folder given for a file or a file for a folder; `-`
    /// is standard output for the text outputs and refused, with a reason, for files of other
    /// formats and for folders.
    #[test]
    fn every_output_is_checked_as_it_is_parsed() {
        const WRITES: [&str; 8] = [
            "out",
            "json",
            "predictions",
            "plot",
            "explain",
            "results",
            "checkpoints",
            "output",
        ];
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a-file.json");
        std::fs::write(&file, "{}").unwrap();
        let mut outputs = Vec::new();
        for (path, a) in arguments() {
            let quickstart_data = path == "airloc quickstart" && a.get_id() == "data";
            if a.get_value_parser().type_id() != std::any::TypeId::of::<PathBuf>()
                || !(WRITES.contains(&a.get_id().as_str()) || quickstart_data)
            {
                continue;
            }
            let Some(long) = a.get_long() else { continue };
            let parse = |value: &str| {
                let mut words: Vec<&str> = path.split(' ').collect();
                words.extend([format!("--{long}").leak() as &str, value]);
                help::reference()
                    .try_get_matches_from(words)
                    .err()
                    .map(|e| e.kind())
            };
            let refused = Some(clap::error::ErrorKind::ValueValidation);
            let under = file.join("x.json");
            assert_eq!(
                parse(&under.display().to_string()),
                refused,
                "{path} --{long} under a file"
            );
            let (as_dir, as_file) = (
                parse(&dir.path().display().to_string()),
                parse(&file.display().to_string()),
            );
            assert!(
                as_dir == refused || as_file == refused,
                "{path} --{long}: neither a folder nor a file refused"
            );
            let text = ["json", "predictions"].contains(&long) || path == "airloc request";
            assert_eq!(parse("-") == refused, !text, "{path} --{long} -");
            outputs.push(format!("{path} --{long}"));
        }
        assert!(outputs.len() >= 20, "outputs found: {outputs:#?}");
    }

    #[test]
    fn the_split_names_the_releases_scenes() {
        use buildings::{SplitArg, resolve};
        let test = resolve(&[], Some(SplitArg::Test));
        assert_eq!(test, ["RPmz2sHmrrY", "S9hNv5qa7GM", "ULsKaCPVFJR"]);
        let train = resolve(&["ignored".into()], Some(SplitArg::Train));
        assert_eq!(train.len(), 11);
        assert!(train.iter().all(|s| !test.contains(s)));
        assert_eq!(resolve(&["a".into()], None), ["a"]);
        assert!(buildings::training(&[], Some(SplitArg::Test)).is_err());
        // Calibrating on the training split: its last building, beside the other ten.
        let select = |split| buildings::Select {
            names: Vec::new(),
            split,
        };
        let (val, distractors) =
            buildings::calibration(&select(Some(SplitArg::Train)), &[]).unwrap();
        assert_eq!(val, [train[10].clone()]);
        assert_eq!(distractors, train[..10]);
        assert!(buildings::calibration(&select(Some(SplitArg::Test)), &[]).is_err());
    }

    #[test]
    fn completions_man_page_and_version_name_what_the_build_has() {
        let mut cmd = <Cli as clap::CommandFactory>::command();
        let mut bash = Vec::new();
        clap_complete::generate(clap_complete::Shell::Bash, &mut cmd, "airloc", &mut bash);
        let bash = String::from_utf8(bash).unwrap();
        assert!(bash.contains("--building") && bash.contains("quickstart"));
        let mut man = Vec::new();
        clap_mangen::Man::new(<Cli as clap::CommandFactory>::command())
            .render(&mut man)
            .unwrap();
        let man = String::from_utf8(man).unwrap();
        assert!(man.starts_with(".ie") && man.contains("quickstart"));
        let v = long_version();
        assert!(v.starts_with(env!("CARGO_PKG_VERSION")), "{v}");
        assert_eq!(v.contains("serve on"), cfg!(feature = "serve"), "{v}");
        assert_eq!(v.contains("wgpu on"), cfg!(feature = "wgpu"), "{v}");
    }
}
