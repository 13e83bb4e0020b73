//! The matching and ensemble of REFERENCE.md section 7 against the release's outputs in
//! `matching_cases.safetensors`.

mod common;

use airloc_infer::matching::{Ensemble, ObjectIndex, Scores, appearance_scores};
use airloc_infer::pr::precision_recall;
use airloc_model::Device;
use airloc_model::nn::tensor_from;
use common::*;

const FILE: &str = "matching_cases.safetensors";

fn stack(prefix: &str, n: usize) -> (Vec<f32>, Vec<usize>, usize) {
    let mut data = Vec::new();
    let mut offsets = vec![0];
    let mut dim = 0;
    for i in 0..n {
        let (d, s) = read_f32(FILE, &format!("{prefix}_{i}_objects"));
        dim = s[1];
        offsets.push(offsets[i] + s[0]);
        data.extend(d);
    }
    (data, offsets, dim)
}

fn matrix(key: &str) -> Scores {
    let (data, s) = read_f32(FILE, key);
    Scores {
        rooms: s[0],
        queries: s[1],
        data,
    }
}

use airloc_model::parity::{max_abs_diff as max_diff, max_abs_diff_f64};

fn appearance_on(device: &Device) -> Scores {
    let (db, db_off, d) = stack("db", 6);
    let (q, q_off, _) = stack("query", 10);
    let index = ObjectIndex::new(tensor_from(db, [db_off[6], d], device), &db_off, device);
    appearance_scores(
        &index,
        tensor_from(q, [q_off[10], d], device),
        &q_off,
        device,
    )
}

#[test]
fn appearance_scores_match_the_release() {
    let expected = matrix("appearance");
    let ours = appearance_on(&Device::flex());
    assert_eq!((ours.rooms, ours.queries), (6, 10));
    let err = max_diff(&ours.data, &expected.data);
    eprintln!("appearance: max |ours - release| = {err:.3e}");
    assert!(err <= 1e-5, "appearance differs by {err}");
}

/// Only in a build with another device to compare with (a test that compares nothing does
/// not count as passed).
#[cfg(any(feature = "ndarray", feature = "wgpu"))]
#[test]
fn appearance_scores_agree_across_devices() {
    let flex = appearance_on(&Device::flex());
    let mut compared = 0;
    if let Some(nd) = ndarray() {
        assert!(max_diff(&flex.data, &appearance_on(&nd).data) <= 1e-5);
        compared += 1;
    }
    if let Some(w) = wgpu() {
        compared += 1;
        let gpu = appearance_on(&w);
        let err = max_diff(&flex.data, &gpu.data);
        eprintln!("appearance flex vs wgpu: {err:.3e}");
        // 10x the 9.5e-7 measured on Mesa's software adapter (sums of up to 10 cosines).
        assert!(err <= 1e-5);
    }
    assert!(
        compared > 0 || cfg!(not(feature = "ndarray")),
        "no device compared"
    );
}

#[test]
fn ensemble_decisions_and_combined_scores_match_the_release() {
    let r = matrix("appearance");
    let g = matrix("geometry");
    let combined = matrix("combined_w10");
    let ens = Ensemble {
        t_diff: 0.1,
        w: 10.0,
    };
    for q in 0..r.queries {
        let ours = ens.combine(&r.column(q), &g.column(q));
        let err = max_diff(&ours, &combined.column(q));
        assert!(err <= 1e-5, "combined_w10 column {q} differs by {err}");
    }
    for t in ["0.1", "0.5", "1.0"] {
        let (best, _) = read_f64(FILE, &format!("best_t{t}"));
        let (used, _) = read_f64(FILE, &format!("used_geometry_t{t}"));
        let ens = Ensemble {
            t_diff: t.parse().unwrap(),
            w: 10.0,
        };
        for q in 0..r.queries {
            let d = ens.decide(&r.column(q), Some(&g.column(q)));
            assert_eq!(d.room, best[q] as usize, "T_diff {t}, query {q}: room");
            assert_eq!(
                d.used_geometry,
                used[q] != 0.0,
                "T_diff {t}, query {q}: geometry"
            );
        }
        eprintln!(
            "T_diff {t}: {} of {} queries use geometry",
            used.iter().filter(|u| **u != 0.0).count(),
            used.len()
        );
    }
}

#[test]
fn precision_recall_curve_and_auc_match_the_release() {
    let scores = matrix("pr_scores");
    let conns = matrix("pr_conns");
    let positive: Vec<bool> = conns.data.iter().map(|c| *c != 0.0).collect();
    let curve = precision_recall(&scores.data, &positive);
    let (expected, shape) = read_f64(FILE, "pr_curve");
    assert_eq!(shape, vec![201, 2]);
    let ours: Vec<f64> = curve.points.iter().flat_map(|p| [p[0], p[1]]).collect();
    let worst = max_abs_diff_f64(&ours, &expected);
    assert!(worst <= 1e-12, "pr_curve differs by {worst}");
    let (auc, _) = read_f64(FILE, "pr_auc");
    eprintln!("PR-AUC ours {} release {}", curve.auc, auc[0]);
    assert!(max_abs_diff_f64(&[curve.auc], &auc) <= 1e-12);
}

#[test]
fn pr_scores_are_the_ensemble_scores_at_t_diff_0_1() {
    let r = matrix("appearance");
    let g = matrix("geometry");
    let expected = matrix("pr_scores");
    let ens = Ensemble::default();
    for q in 0..r.queries {
        let d = ens.decide(&r.column(q), Some(&g.column(q)));
        let err = max_diff(&d.scores, &expected.column(q));
        assert!(err <= 1e-5, "pr_scores column {q} differs by {err}");
    }
}

/// One query at a time takes the host kernel on CPU devices (all ten at once, 70 objects, take
/// the general matrix product): both must give the release's scores.
#[test]
fn one_query_at_a_time_matches_the_release_too() {
    let expected = matrix("appearance");
    let (db, db_off, d) = stack("db", 6);
    let (q, q_off, _) = stack("query", 10);
    for device in std::iter::once(Device::flex()).chain(ndarray()) {
        let index = ObjectIndex::new(
            tensor_from(db.clone(), [db_off[6], d], &device),
            &db_off,
            &device,
        );
        for i in 0..10 {
            let rows = q[q_off[i] * d..q_off[i + 1] * d].to_vec();
            let n = q_off[i + 1] - q_off[i];
            let one =
                appearance_scores(&index, tensor_from(rows, [n, d], &device), &[0, n], &device);
            let err = max_diff(&one.data, &expected.column(i));
            assert!(err <= 1e-5, "query {i} alone differs by {err}");
        }
    }
}
