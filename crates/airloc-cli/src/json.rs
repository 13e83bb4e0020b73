//! `--json <PATH|->`, the same on every command that reports something: the report as JSON,
//! written atomically to PATH, or to standard output for `-` (which then carries nothing else).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use serde::Serialize;

#[derive(Args, Clone, Debug, Default)]
pub struct JsonArg {
    /// Also write what this command reports as JSON: to PATH, or to standard output for `-`
    /// (which then carries nothing else).
    #[arg(long, value_name = "PATH|-")]
    pub json: Option<PathBuf>,
}

impl JsonArg {
    /// Whether the JSON takes standard output, so the human-readable report stays off it.
    pub fn on_stdout(&self) -> bool {
        self.json.as_deref().is_some_and(|p| p.as_os_str() == "-")
    }

    /// Write `value` where `--json` says, if it says.
    pub fn write(&self, value: &impl Serialize) -> Result<()> {
        match &self.json {
            None => {}
            Some(_) if self.on_stdout() => println!("{}", serde_json::to_string_pretty(value)?),
            Some(path) => {
                airloc_data::atomic::write_atomic(path, &serde_json::to_vec_pretty(value)?)?;
                println!("wrote {}", path.display());
            }
        }
        Ok(())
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
