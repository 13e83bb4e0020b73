//! `--json <PATH|->`, the same on every command that reports something: the report as JSON,
//! written atomically to PATH, or to standard output for `-` (which then carries nothing else).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use serde::Serialize;

#[derive(Args, Clone, Debug, Default)]
pub(crate) struct JsonArg {
    /// Also write what this command reports as JSON: to PATH, or to standard output for `-`
    /// (which then carries nothing else). Shares there are fractions in [0, 1] where the
    /// tables print percent.
    #[arg(long, value_name = "PATH|-", value_parser = crate::values::output(&["json"], true))]
    pub(crate) json: Option<PathBuf>,
    /// Another output of the command takes standard output (`--predictions -`): the report
    /// stays off it, as for `--json -`.
    #[arg(skip)]
    pub(crate) other_on_stdout: bool,
}

impl JsonArg {
    /// Whether standard output is taken (by the JSON or another output), so the human-readable
    /// report stays off it.
    pub(crate) fn on_stdout(&self) -> bool {
        self.json_on_stdout() || self.other_on_stdout
    }

    fn json_on_stdout(&self) -> bool {
        self.json.as_deref().is_some_and(|p| p.as_os_str() == "-")
    }

    /// Write `value` (a JSON object) where `--json` says, if it says, as a [`document`].
    pub(crate) fn write(&self, value: &impl Serialize) -> Result<()> {
        match &self.json {
            None => {}
            Some(_) if self.json_on_stdout() => println!("{}", document(value)?),
            Some(path) => {
                write_document(path, value)?;
                if !self.other_on_stdout {
                    crate::log::status!("wrote {}", path.display());
                }
            }
        }
        Ok(())
    }
}

/// The version of the JSON every command writes: raised when a field changes meaning or goes
/// away (a field added leaves it). Values named `accuracy`, `precision`, `recall`, `f1` and
/// `pr_auc` are fractions in [0, 1]; tables print them in percent.
pub(crate) const SCHEMA_VERSION: u32 = 1;

/// `value`, a JSON object, with `schema_version` first, pretty-printed. Written straight from
/// `value` (not through `serde_json::Value`, which would widen every f32 to f64 digits).
pub(crate) fn document(value: &impl Serialize) -> Result<String> {
    let text = serde_json::to_string_pretty(value)?;
    let version = format!("\"schema_version\": {SCHEMA_VERSION}");
    if text == "{}" {
        return Ok(format!("{{\n  {version}\n}}"));
    }
    match text.strip_prefix("{\n") {
        Some(rest) => Ok(format!("{{\n  {version},\n{rest}")),
        None => anyhow::bail!("a JSON document is an object, not {text}"),
    }
}

/// A [`document`] written atomically to `path`.
pub(crate) fn write_document(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = document(value)?;
    airloc_data::atomic::write_atomic(path, text.as_bytes())?;
    Ok(())
}

/// A weights file: where it was and its SHA-256 (as `sha256sum` prints it).
#[derive(Serialize)]
pub(crate) struct WeightsFile {
    path: PathBuf,
    sha256: String,
}

impl WeightsFile {
    pub(crate) fn of(path: &Path) -> Result<WeightsFile> {
        use sha2::{Digest, Sha256};
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let digest = Sha256::digest(&bytes);
        Ok(WeightsFile {
            path: path.to_path_buf(),
            sha256: digest.iter().map(|b| format!("{b:02x}")).collect(),
        })
    }
}

/// An evaluation report with what produced it: the project's version and the weights files
/// (`eval --json` and the quickstart's `quickstart.json`).
#[derive(Serialize)]
pub(crate) struct Produced<'a> {
    pub(crate) airloc_version: &'static str,
    pub(crate) netvlad: WeightsFile,
    pub(crate) geometry: Option<WeightsFile>,
    pub(crate) gcn: Option<WeightsFile>,
    /// `--ensemble`'s file: the ensemble chosen on validation, reported beside the main one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) chosen_ensemble: Option<airloc_train::geometry::ChosenEnsemble>,
    #[serde(flatten)]
    pub(crate) report: &'a airloc_infer::eval::Report,
}

impl<'a> Produced<'a> {
    pub(crate) fn of(
        netvlad: &Path,
        geometry: Option<&Path>,
        gcn: Option<&Path>,
        report: &'a airloc_infer::eval::Report,
    ) -> Result<Produced<'a>> {
        Ok(Produced {
            airloc_version: env!("CARGO_PKG_VERSION"),
            netvlad: WeightsFile::of(netvlad)?,
            geometry: geometry.map(WeightsFile::of).transpose()?,
            gcn: gcn.map(WeightsFile::of).transpose()?,
            chosen_ensemble: None,
            report,
        })
    }
}

/// `println!` unless the JSON takes standard output.
macro_rules! say {
    ($json:expr, $($arg:tt)*) => {
        if !$json.on_stdout() {
            println!($($arg)*);
        }
    };
}
pub(crate) use say;
