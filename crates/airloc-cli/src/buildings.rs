//! Which buildings a command reads: named with `--building`, or the release's split with
//! `--split` (`airloc_data::reloc::Split`).

use airloc_data::reloc::Split;
use clap::{Args, ValueEnum};

/// `--building` or `--split`: the buildings a command reads (every one of the dataset when
/// neither is given).
#[derive(Args, Clone, Debug, Default)]
pub struct Select {
    /// Buildings (the release's scenes), comma-separated (default: every building of the dataset).
    #[arg(
        long = "building",
        alias = "scenes",
        alias = "scene",
        value_delimiter = ',',
        value_name = "NAMES"
    )]
    pub names: Vec<String>,
    /// The release's split instead of --building: `test` (its 3 evaluated scenes) or `train` (the 11 others).
    #[arg(long, value_enum, conflicts_with = "names")]
    pub split: Option<SplitArg>,
}

impl Select {
    /// The buildings chosen; empty for all.
    pub fn names(&self) -> Vec<String> {
        resolve(&self.names, self.split)
    }
}

/// `--split`: the release's Reloc110 split by scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SplitArg {
    /// RPmz2sHmrrY, S9hNv5qa7GM, ULsKaCPVFJR: the scenes the release's `config/eval_Airloc.yaml` evaluates.
    Test,
    /// The 11 other scenes listed (commented out) in the release's configs.
    Train,
}

impl From<SplitArg> for Split {
    fn from(s: SplitArg) -> Split {
        match s {
            SplitArg::Test => Split::Test,
            SplitArg::Train => Split::Train,
        }
    }
}

/// The buildings named, or the split's (clap keeps the two flags apart).
pub fn resolve(named: &[String], split: Option<SplitArg>) -> Vec<String> {
    match split {
        Some(s) => Split::from(s)
            .scenes()
            .iter()
            .map(|s| s.to_string())
            .collect(),
        None => named.to_vec(),
    }
}

/// The buildings to train on (or to draw NetVLAD's descriptors from): the test split is refused,
/// since the tables report it.
pub fn training(named: &[String], split: Option<SplitArg>) -> anyhow::Result<Vec<String>> {
    if split == Some(SplitArg::Test) {
        return Err(crate::Usage(
            "--split test: the test split is what the tables report; train on --split train (or name buildings with --building)".into(),
        )
        .into());
    }
    Ok(resolve(named, split))
}
