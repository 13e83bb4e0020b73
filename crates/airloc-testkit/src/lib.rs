//! The test kit, for this workspace's tests and benches only (a dev-dependency; the product
//! never links it): where the fixtures are, the fuzz sweeps' inputs, answers compared on the
//! wire, and the skip of a comparison against wgpu where no adapter answers.
//!
//! The fixture folders are the repository's byte-identical copy of the release's outputs under
//! `tests/fixtures/` (see its README), unless an environment variable names another copy
//! (fixtures regenerated with another seed, say).

use airloc_infer::Method;
use airloc_model::Device;
use std::path::PathBuf;

/// Checkpoints, inputs and outputs written by torch with the release's modules:
/// `$AIRLOC_PARITY_FIXTURES`, else `tests/fixtures/parity` (the folder `airloc parity` reads).
pub fn parity() -> PathBuf {
    airloc_model::parity::default_fixtures()
}

/// A small dataset in the release's layout: `$AIRLOC_RELOC_FIXTURE`, else
/// `tests/fixtures/reloc110-mini`.
pub fn reloc_mini() -> PathBuf {
    std::env::var_os("AIRLOC_RELOC_FIXTURE")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/reloc110-mini")
        })
}

/// The fuzz sweeps' inputs: `good` with one bit flipped, `cases` times (or `$AIRLOC_FUZZ_CASES`
/// times), at positions from a fixed xorshift sequence seeded by `seed`; each with the byte it
/// changed. A sweep that would flip nothing fails the test that asked for it: an empty
/// `good`, and `$AIRLOC_FUZZ_CASES` set to 0 or to something not a count, are refused.
pub fn bit_flips(good: &[u8], cases: usize, seed: u64) -> impl Iterator<Item = (usize, Vec<u8>)> {
    let cases = match std::env::var("AIRLOC_FUZZ_CASES") {
        Ok(v) => match v.trim().parse::<usize>() {
            Ok(n) if n > 0 => n,
            _ => panic!("AIRLOC_FUZZ_CASES={v:?}: expected a count of bit flips above 0"),
        },
        Err(_) => cases,
    };
    assert!(
        cases > 0 && !good.is_empty(),
        "a bit-flip sweep that flips nothing"
    );
    let mut state = seed | 1;
    let good = good.to_vec();
    (0..cases).map(move |_| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let mut bytes = good.clone();
        let at = (state as usize) % bytes.len().max(1);
        if let Some(b) = bytes.get_mut(at) {
            *b ^= 1 << (state >> 61);
        }
        (at, bytes)
    })
}

/// For tests and checks that compare against wgpu: the device as `wgpu_if_available`, a skip
/// (reported, naming `what`) when there is none, and a panic instead when the environment sets
/// `AIRLOC_REQUIRE_WGPU` (CI's wgpu step), so a skipped comparison cannot pass there.
pub fn wgpu_or_skip(what: &str) -> Option<Device> {
    let d = airloc_model::wgpu_if_available();
    if d.is_none() {
        let why = if airloc_model::WGPU_BUILT {
            "no wgpu adapter answered"
        } else {
            "this build has no wgpu feature"
        };
        assert!(
            std::env::var_os("AIRLOC_REQUIRE_WGPU").is_none(),
            "AIRLOC_REQUIRE_WGPU is set but {why}: {what} cannot run"
        );
        eprintln!("{why}: {what} skipped");
    }
    d
}

/// Two answers as the wire carries them (`Located` as JSON), compared number by number: the
/// same method, rooms, decision and object count, and every score the same finite number. A
/// NaN, which serde writes as `null`, fails here even where both sides hold one; so does a
/// gap missing from a method that reports one ([`Method::reports_gap`]).
pub fn same_answer(
    got: &serde_json::Value,
    want: &serde_json::Value,
) -> std::result::Result<(), String> {
    let number = |v: &serde_json::Value, what: &str| -> std::result::Result<f64, String> {
        v.as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("{what}: {v} is not a finite number"))
    };
    for field in [
        "method",
        "used_geometry",
        "objects",
        "verdict",
        "calibrated",
    ] {
        if got[field] != want[field] || got[field].is_null() {
            return Err(format!("{field}: {} against {}", got[field], want[field]));
        }
    }
    let method = want["method"]
        .as_str()
        .and_then(|m| Method::parse(m).ok())
        .ok_or_else(|| format!("method: {} is not a method", want["method"]))?;
    if method.reports_gap() || !got["gap"].is_null() || !want["gap"].is_null() {
        let (g, w) = (
            number(&got["gap"], "gap")?,
            number(&want["gap"], "expected gap")?,
        );
        if g.to_bits() != w.to_bits() {
            return Err(format!("gap: {g} against {w}"));
        }
    }
    if !got["confidence"].is_null() || !want["confidence"].is_null() {
        let (g, w) = (
            number(&got["confidence"], "confidence")?,
            number(&want["confidence"], "expected confidence")?,
        );
        if g.to_bits() != w.to_bits() {
            return Err(format!("confidence: {g} against {w}"));
        }
    }
    if got["matches"] != want["matches"] {
        return Err(format!(
            "matches: {} against {}",
            got["matches"], want["matches"]
        ));
    }
    for (i, m) in got["matches"].as_array().into_iter().flatten().enumerate() {
        number(&m["cosine"], &format!("matches[{i}].cosine"))?;
    }
    let (Some(g), Some(w)) = (got["ranked"].as_array(), want["ranked"].as_array()) else {
        return Err("ranked: not a list".into());
    };
    if g.len() != w.len() {
        return Err(format!("ranked: {} rooms against {}", g.len(), w.len()));
    }
    for (i, (g, w)) in g.iter().zip(w).enumerate() {
        for key in ["building", "room"] {
            if g[key] != w[key] || !g[key].is_string() {
                return Err(format!("ranked[{i}].{key}: {} against {}", g[key], w[key]));
            }
        }
        if !g["geometry"].is_null() || !w["geometry"].is_null() {
            let what = format!("ranked[{i}].geometry");
            let (a, b) = (
                number(&g["geometry"], &what)?,
                number(&w["geometry"], &what)?,
            );
            if a.to_bits() != b.to_bits() {
                return Err(format!("{what}: {a} against {b}"));
            }
        }
        for key in ["score", "raw"] {
            let what = format!("ranked[{i}].{key}");
            let (a, b) = (number(&g[key], &what)?, number(&w[key], &what)?);
            if a.to_bits() != b.to_bits() {
                return Err(format!("{what}: {a} against {b}"));
            }
        }
    }
    Ok(())
}
