//! Parity with the release: the fixtures' torch-computed outputs, on every device.

mod common;

use airloc_model::parity::{self, Check, Tolerances};
use airloc_model::{Device, Engine};

const CPU: Tolerances = Tolerances::CPU;
use common::*;

fn assert_passed(device: &str, checks: &[Check]) {
    for c in checks {
        eprintln!(
            "[{device}] {}: max error {:e} (tolerance {:e})",
            c.name, c.max_error, c.tolerance
        );
    }
    for c in checks {
        assert!(
            c.passed(),
            "[{device}] {}: max error {} > {}",
            c.name,
            c.max_error,
            c.tolerance
        );
    }
}

#[test]
fn netvlad_matches_the_release_on_flex() {
    let d = Device::flex();
    let checks = [
        parity::netvlad(&fixtures(), "netvlad.pth", &d, CPU.netvlad).unwrap(),
        parity::netvlad(&fixtures(), "netvlad_dataparallel.pth", &d, CPU.netvlad).unwrap(),
        parity::netvlad_on(&fixtures(), "netvlad.pth", Engine::Burn, &d, CPU.netvlad).unwrap(),
    ];
    assert_eq!(Engine::for_device(&d), Engine::Host);
    assert_passed("flex", &checks);
}

#[test]
fn geometric_features_match_the_release() {
    assert_passed(
        "f64",
        &[parity::features(&fixtures(), CPU.features).unwrap()],
    );
}

#[test]
fn geometry_matches_the_release_on_flex() {
    assert_passed(
        "flex",
        &parity::geometry(&fixtures(), &Device::flex(), CPU.geometry).unwrap(),
    );
}

#[test]
fn gcn_matches_the_release_on_flex() {
    assert_passed(
        "flex",
        &[parity::gcn(&fixtures(), &Device::flex(), CPU.gcn).unwrap()],
    );
}

#[cfg(feature = "ndarray")]
#[test]
fn parity_holds_on_ndarray() {
    let d = ndarray().unwrap();
    assert_passed("ndarray", &parity::all(&fixtures(), &d).unwrap());
}

#[cfg(feature = "wgpu")]
#[test]
fn parity_holds_on_wgpu() {
    let Some(d) = wgpu() else { return };
    assert_passed("wgpu", &parity::all(&fixtures(), &d).unwrap());
}
