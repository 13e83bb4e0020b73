//! The one `--device` flag (global: every subcommand takes it), and the one place its name
//! becomes a `Device`.

use airloc_model::Device;
use anyhow::{Result, bail};
use clap::ValueEnum;

/// Where tensors live.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum Backend {
    // burn's pure-Rust CPU backend, the default (plain comments: the flag's help says it all).
    Flex,
    Ndarray,
    Wgpu,
}

impl Backend {
    /// The flag's value (`--device flex`), as a child process is given it.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::Ndarray => "ndarray",
            Backend::Wgpu => "wgpu",
        }
    }

    pub(crate) fn device(self) -> Result<Device> {
        Ok(match self {
            Backend::Flex => Device::flex(),
            Backend::Ndarray => match airloc_model::ndarray_device() {
                Some(d) => d,
                None => bail!(
                    "device `ndarray`: this build has no ndarray backend; rebuild with `--features ndarray` \
                     (e.g. `cargo build --release -p airloc-cli --features ndarray`), or use flex"
                ),
            },
            Backend::Wgpu => match airloc_model::wgpu_device() {
                Some(d) => d,
                None => bail!(
                    "device `wgpu`: this build has no wgpu backend; rebuild with `--features wgpu` \
                     (e.g. `cargo build --release -p airloc-cli --features wgpu`), or use flex"
                ),
            },
        })
    }
}

/// Who computes training steps (`airloc train --engine`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(crate) enum EngineArg {
    // Plain comments: the flag's help names both.
    Host,
    Burn,
}

impl EngineArg {
    pub(crate) fn engine(self) -> airloc_model::Engine {
        match self {
            EngineArg::Host => airloc_model::Engine::Host,
            EngineArg::Burn => airloc_model::Engine::Burn,
        }
    }
}
