//! Which buildings a command reads: named with `--building`, or the release's split with
//! `--split` (`airloc_data::reloc::Split`).

use airloc_data::reloc::Split;
use clap::{Args, ValueEnum};

/// `--building` or `--split`: the buildings a command reads (every one of the dataset when
/// neither is given).
#[derive(Args, Clone, Debug, Default)]
pub(crate) struct Select {
    /// Buildings (the release's scenes), comma-separated (default: every building of the dataset).
    #[arg(long = "building", value_delimiter = ',', value_name = "NAMES")]
    pub(crate) names: Vec<String>,
    /// The release's split instead of --building: `test` (its 3 evaluated buildings) or `train` (the 11 others).
    #[arg(long, value_enum, conflicts_with = "names")]
    pub(crate) split: Option<SplitArg>,
}

impl Select {
    /// The buildings chosen; empty for all.
    pub(crate) fn names(&self) -> Vec<String> {
        resolve(&self.names, self.split)
    }
}

/// `--split`: the release's Reloc110 split by building.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub(crate) enum SplitArg {
    /// RPmz2sHmrrY, S9hNv5qa7GM, ULsKaCPVFJR: the buildings the release's `config/eval_Airloc.yaml` evaluates.
    Test,
    /// The 11 other buildings listed (commented out) in the release's configs.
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
pub(crate) fn resolve(named: &[String], split: Option<SplitArg>) -> Vec<String> {
    match split {
        Some(s) => Split::from(s)
            .scenes()
            .iter()
            .map(|s| s.to_string())
            .collect(),
        None => named.to_vec(),
    }
}

/// The buildings of `names` that the tables report: the release's test split, the synthetic
/// world's `test*` buildings.
fn reported(names: &[String]) -> Vec<&str> {
    names
        .iter()
        .map(String::as_str)
        .filter(|n| n.starts_with("test") || Split::Test.scenes().contains(n))
        .collect()
}

/// The buildings to calibrate on: validation buildings, never those the tables report (the
/// release's test split, the synthetic world's `test*` buildings), refused by name.
pub(crate) fn validation(named: &[String], split: Option<SplitArg>) -> anyhow::Result<Vec<String>> {
    let names = resolve(named, split);
    let list = reported(&names);
    if split == Some(SplitArg::Test) || !list.is_empty() {
        return Err(crate::Usage(format!(
            "{} held out for the tables: calibrate on validation buildings (e.g. --building val00), never on a building a table reports",
            if list.is_empty() { "--split test is".to_string() } else { format!("{} {}", list.join(", "), if list.len() == 1 { "is" } else { "are" }) }
        ))
        .into());
    }
    if names.is_empty() {
        return Err(crate::Usage(
            "name the validation buildings to calibrate on with --building (e.g. --building val00)"
                .into(),
        )
        .into());
    }
    Ok(names)
}

/// A calibration's validation buildings and distractors. `--split train` without
/// `--distractors` calibrates on the split's last building, the one `airloc train --split train`
/// holds out for validation, beside the other training buildings' rooms.
pub(crate) fn calibration(
    select: &Select,
    named_distractors: &[String],
) -> anyhow::Result<(Vec<String>, Vec<String>)> {
    if select.split == Some(SplitArg::Train) && named_distractors.is_empty() {
        let mut rest = select.names();
        let last = rest.pop().into_iter().collect::<Vec<_>>();
        return Ok((last, rest));
    }
    let buildings = validation(&select.names, select.split)?;
    let distractors = distractors(named_distractors, &buildings)?;
    Ok((buildings, distractors))
}

/// A calibration's distractors: buildings whose rooms join the validation buildings' list
/// (their queries not asked), neither a validation building nor one a table reports.
pub(crate) fn distractors(named: &[String], validation: &[String]) -> anyhow::Result<Vec<String>> {
    let held_out = reported(named);
    if !held_out.is_empty() {
        return Err(crate::Usage(format!(
            "--distractors {}: held out for the tables; take distractors from the training buildings (e.g. --distractors train00,train01)",
            held_out.join(", ")
        ))
        .into());
    }
    if let Some(v) = named.iter().find(|n| validation.contains(n)) {
        return Err(crate::Usage(format!(
            "--distractors {v}: already a validation building (--building); a distractor's queries are not asked"
        ))
        .into());
    }
    let mut out: Vec<String> = Vec::new();
    for n in named.iter().filter(|n| !n.is_empty()) {
        if !out.contains(n) {
            out.push(n.clone());
        }
    }
    Ok(out)
}

/// The buildings to train on (or to draw NetVLAD's descriptors from): the test split is refused,
/// since the tables report it.
pub(crate) fn training(named: &[String], split: Option<SplitArg>) -> anyhow::Result<Vec<String>> {
    if split == Some(SplitArg::Test) {
        return Err(crate::Usage(
            "--split test: the test split is what the tables report; train on --split train (or name buildings with --building)".into(),
        )
        .into());
    }
    Ok(resolve(named, split))
}
