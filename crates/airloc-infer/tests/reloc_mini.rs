//! Evaluation on `reloc110-mini` with the parity fixture's weights, against the protocol of
//! REFERENCE.md sections 6 and 7 computed here independently: objects grouped by hand, NetVLAD
//! one object at a time, the literal edge-space geometry module, cosines, the ensemble and
//! precision/recall in f64 loops.

mod common;

use airloc_data::geometric_features;
use airloc_data::reloc::{ImageObjects, RawObject};
use airloc_data::scene::SceneData;
use airloc_infer::eval::{EvalOptions, Report, Scope};
use airloc_infer::{Encoders, Ensemble, Method, evaluate};
use airloc_model::Device;
use airloc_model::nn::{tensor_from, to_vec};
use common::*;

fn encoders(device: Device) -> Encoders {
    let p = parity_dir();
    Encoders::load(
        device,
        &p.join("netvlad.pth"),
        Some(&p.join("geometry_dataparallel.pth")),
        Some(&p.join("gcn_small.pth")),
    )
    .expect("fixture weights load")
}

/// A place as the protocol defines it: objects with more than 3 keypoints, grouped by id in
/// first-seen order; per object the NetVLAD vectors of its views and their features.
struct Reference {
    key: String,
    objects: Vec<(Vec<f64>, [f64; 12])>,
}

fn reference_place(enc: &Encoders, key: &str, images: &[&ImageObjects]) -> Reference {
    let mut groups: Vec<(String, Vec<&RawObject>)> = Vec::new();
    for img in images {
        for o in img.objects.iter().filter(|o| o.points.len() > 3) {
            match groups.iter_mut().find(|(id, _)| *id == o.id) {
                Some((_, v)) => v.push(o),
                None => groups.push((o.id.clone(), vec![o])),
            }
        }
    }
    let objects = groups
        .iter()
        .map(|(_, views)| {
            let mut vlad = vec![0.0f64; 8192];
            let mut feat = [0.0f64; 12];
            for v in views {
                let n = v.points.len();
                let out = to_vec(enc.netvlad().forward(
                    tensor_from(v.descs.clone(), [1, n, 256], enc.device()),
                    tensor_from(vec![1.0; n], [1, n], enc.device()),
                ));
                for (a, b) in vlad.iter_mut().zip(out) {
                    *a += b as f64;
                }
                let pts: Vec<[f64; 2]> = v
                    .points
                    .iter()
                    .map(|p| [p[0] as f64, p[1] as f64])
                    .collect();
                for (a, b) in feat.iter_mut().zip(geometric_features(&pts).unwrap()) {
                    *a += b as f64;
                }
            }
            let k = views.len() as f64;
            vlad.iter_mut().for_each(|a| *a /= k);
            feat.iter_mut().for_each(|a| *a /= k);
            (vlad, feat)
        })
        .collect();
    Reference {
        key: key.to_string(),
        objects,
    }
}

fn geometry_embedding(enc: &Encoders, place: &Reference) -> Vec<f64> {
    let z = place.objects.len();
    let feats: Vec<f32> = place
        .objects
        .iter()
        .flat_map(|(_, f)| f.iter().map(|v| *v as f32))
        .collect();
    let g = enc.geometry().unwrap();
    to_vec(g.forward_edges(tensor_from(feats, [z, 12], enc.device())))
        .into_iter()
        .map(f64::from)
        .collect()
}

fn cos(a: &[f64], b: &[f64]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
    dot / (na * nb)
}

fn unit(v: &[f64]) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.iter().map(|x| x / n).collect()
}

/// Two geometry scores closer than this are a tie at f32 precision (unit vectors' dot products).
const GEOMETRY_TIE: f64 = 1e-5;

struct Expected {
    queries: usize,
    /// Queries asked whose room the database left out.
    room_missing: usize,
    /// Queries left out (4 objects or fewer).
    few_objects: usize,
    correct: usize,
    used_geometry: usize,
    auc: f64,
    appearance_correct: usize,
    appearance_auc: f64,
    /// Rooms ranked by `r_r · r_q` alone: queries surely and possibly correct (ties within
    /// [`GEOMETRY_TIE`]).
    geometry_correct: [usize; 2],
    /// A perfect geometry: the true room whenever the query is ambiguous and the truth's
    /// appearance is within T_diff of the best.
    ceiling_correct: usize,
    /// The sum over queries of one over their rooms.
    chance: f64,
}

fn pr_auc(pairs: &[(f64, bool)]) -> f64 {
    let positives = pairs.iter().filter(|p| p.1).count() as f64;
    let mut curve = Vec::new();
    for i in 0..=200 {
        let thr = i as f64 / 200.0;
        let m: Vec<_> = pairs.iter().filter(|p| p.0 > thr).collect();
        let tp = m.iter().filter(|p| p.1).count() as f64;
        let precision = if m.is_empty() {
            1.0
        } else {
            tp / m.len() as f64
        };
        curve.push((precision, tp / positives));
    }
    curve
        .windows(2)
        .map(|w| (w[0].1 - w[1].1) * (w[0].0 + w[1].0) / 2.0)
        .sum()
}

/// The whole protocol for database K and one image per query, T_diff 0.1, w 10: every query
/// against the rooms of all scenes (`Scope::All`, the release's) or of its own scene.
fn expected(enc: &Encoders, scenes: &[SceneData], k: u32, scope: Scope) -> Expected {
    let (mut queries, mut correct, mut used) = (0, 0, 0);
    let (mut room_missing, mut few_objects) = (0, 0);
    let (mut app_correct, mut pairs, mut app_pairs) = (0, Vec::new(), Vec::new());
    let mut geometry_correct = [0, 0];
    let (mut ceiling_correct, mut chance) = (0, 0.0);
    let databases: Vec<Vec<Reference>> = scenes
        .iter()
        .map(|s| {
            s.rooms
                .iter()
                .map(|r| {
                    let imgs: Vec<&ImageObjects> = (0..k)
                        .map(|id| &r.images.iter().find(|(i, _)| *i == id).unwrap().1)
                        .collect();
                    reference_place(enc, &s.room_key(&r.name), &imgs)
                })
                .filter(|p| p.objects.len() > 4)
                .collect()
        })
        .collect();
    for (si, s) in scenes.iter().enumerate() {
        let rooms: Vec<&Reference> = match scope {
            Scope::All => databases.iter().flatten().collect(),
            Scope::Building => databases[si].iter().collect(),
        };
        let room_geo: Vec<Vec<f64>> = rooms.iter().map(|r| geometry_embedding(enc, r)).collect();
        for q in &s.queries {
            let place = reference_place(enc, &q.room_key, &[&q.image]);
            if place.objects.len() <= 4 {
                few_objects += 1;
                continue;
            }
            // A query of a room the database left out is asked all the same: a miss.
            let truth = rooms.iter().position(|r| r.key == place.key);
            room_missing += truth.is_none() as usize;
            queries += 1;
            let r: Vec<f64> = rooms
                .iter()
                .map(|room| {
                    place
                        .objects
                        .iter()
                        .map(|(o, _)| {
                            room.objects
                                .iter()
                                .map(|(x, _)| cos(x, o))
                                .fold(f64::NEG_INFINITY, f64::max)
                        })
                        .sum()
                })
                .collect();
            let first = |v: &[f64]| (0..v.len()).fold(0, |b, i| if v[i] > v[b] { i } else { b });
            let mut sorted = r.clone();
            sorted.sort_by(|a, b| b.total_cmp(a));
            let gap = sorted[0] - sorted[1];
            let rn = unit(&r);
            let qg = geometry_embedding(enc, &place);
            let g: Vec<f64> = room_geo
                .iter()
                .map(|rg| rg.iter().zip(&qg).map(|(a, b)| a * b).sum())
                .collect();
            // The parity weights embed rooms alike (cosines of 0.9999999), so rooms within f32's
            // reach of the best are ties: correct for sure when the truth leads by more, possibly
            // when it is among them.
            let best = g.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if let Some(t) = truth {
                let lead = g
                    .iter()
                    .enumerate()
                    .all(|(i, v)| i == t || g[t] - v > GEOMETRY_TIE);
                geometry_correct[0] += lead as usize;
                geometry_correct[1] += (g[t] >= best - GEOMETRY_TIE) as usize;
            }
            chance += 1.0 / rooms.len() as f64;
            ceiling_correct += match truth {
                Some(t) if gap <= 0.1 => sorted[0] - r[t] <= 0.1,
                t => t == Some(first(&r)),
            } as usize;
            let scores: Vec<f64>;
            let answer;
            if gap > 0.1 {
                answer = first(&r);
                scores = rn.clone();
            } else {
                used += 1;
                let gn = unit(&g);
                let combined: Vec<f64> = rn.iter().zip(&gn).map(|(a, b)| 10.0 * a + b).collect();
                answer = first(&combined);
                scores = combined.iter().map(|v| v / 11.0).collect();
            }
            correct += (Some(answer) == truth) as usize;
            app_correct += (Some(first(&r)) == truth) as usize;
            for (i, s) in scores.iter().enumerate() {
                pairs.push((*s, Some(i) == truth));
                app_pairs.push((rn[i], Some(i) == truth));
            }
        }
    }
    Expected {
        queries,
        room_missing,
        few_objects,
        correct,
        used_geometry: used,
        auc: pr_auc(&pairs),
        appearance_correct: app_correct,
        appearance_auc: pr_auc(&app_pairs),
        geometry_correct,
        ceiling_correct,
        chance,
    }
}

fn engine(
    enc: &Encoders,
    scenes: &[SceneData],
    ks: Vec<usize>,
    methods: Vec<Method>,
    scope: Scope,
) -> Report {
    let opts = EvalOptions {
        scope,
        ks,
        methods,
        ..EvalOptions::default()
    };
    evaluate(enc, scenes, &opts, &|_, _| {}).expect("evaluation runs")
}

fn equals_the_protocol(scope: Scope) {
    let enc = encoders(Device::flex());
    let scenes = scenes();
    let report = engine(
        &enc,
        &scenes,
        vec![1, 2, 3],
        vec![Method::Airloc, Method::Appearance, Method::Geometry],
        scope,
    );
    assert_eq!(report.scope, scope);
    // The branches the comparison exists for must be taken at some K: geometry deciding a
    // query, and a query whose room was left out of the database.
    let (mut with_geometry, mut of_missing_rooms) = (0, 0);
    for k in 1..=3u32 {
        let e = expected(&enc, &scenes, k, scope);
        let a = report
            .row(Method::Airloc, k as usize, Some(Ensemble::default()))
            .unwrap();
        let p = report.row(Method::Appearance, k as usize, None).unwrap();
        eprintln!(
            "scope {}, K = {k}: {} queries asked ({} of a left-out room), {} left out; airloc {}/{} correct ({} with geometry), PR-AUC ours {:.6} protocol {:.6}; appearance {}/{} PR-AUC {:.6} vs {:.6}",
            scope.name(),
            a.queries,
            a.room_missing,
            a.skipped,
            (a.accuracy * a.queries as f64).round(),
            e.correct,
            a.used_geometry,
            a.pr_auc,
            e.auc,
            (p.accuracy * p.queries as f64).round(),
            e.appearance_correct,
            p.pr_auc,
            e.appearance_auc
        );
        assert!(e.queries > 0);
        for row in [a, p] {
            assert_eq!(row.queries, e.queries, "K = {k}: queries asked");
            assert_eq!(
                row.room_missing, e.room_missing,
                "K = {k}: of a left-out room"
            );
            assert_eq!(row.skipped, e.few_objects, "K = {k}: queries left out");
        }
        assert_eq!(
            a.accuracy,
            e.correct as f64 / e.queries as f64,
            "K = {k}: airloc accuracy"
        );
        assert_eq!(
            a.used_geometry, e.used_geometry,
            "K = {k}: queries with geometry"
        );
        with_geometry += a.used_geometry;
        of_missing_rooms += a.room_missing;
        assert!((a.pr_auc - e.auc).abs() <= 1e-9, "K = {k}: airloc PR-AUC");
        assert_eq!(p.accuracy, e.appearance_correct as f64 / e.queries as f64);
        assert!(
            (p.pr_auc - e.appearance_auc).abs() <= 1e-9,
            "K = {k}: appearance PR-AUC"
        );
        // Each accuracy carries Wilson's interval; airloc carries its paired gain over
        // appearance on the same queries.
        for (row, correct) in [(a, e.correct), (p, e.appearance_correct)] {
            let [lo, hi] = row.accuracy_interval;
            assert_eq!(
                row.accuracy_interval,
                airloc_infer::stats::wilson_interval(correct, e.queries)
            );
            assert!(lo <= row.accuracy && row.accuracy <= hi && hi - lo > 0.0);
        }
        // The ceiling and chance as the protocol computes them; the null's draws all counted.
        let ceiling = a.ceiling_gain.expect("airloc rows carry the ceiling");
        let want = (e.ceiling_correct as f64 - e.appearance_correct as f64) / e.queries as f64;
        assert!(
            (ceiling - want).abs() < 1e-12,
            "K = {k}: ceiling {ceiling} against {want}"
        );
        for row in [a, p] {
            assert!(
                (row.chance - e.chance / e.queries as f64).abs() < 1e-12,
                "K = {k}: chance"
            );
        }
        let null = a.null_gain.expect("airloc rows carry the null");
        assert_eq!(null.draws, airloc_infer::eval::NULL_DRAWS);
        assert!(
            -1.0 <= null.mean && null.mean <= null.p95 && null.p95 <= 1.0,
            "{null:?}"
        );
        assert!(p.null_gain.is_none() && p.ceiling_gain.is_none());
        let g = a.gain_over_appearance.expect("airloc rows carry the gain");
        assert!((g.gain - (a.accuracy - p.accuracy)).abs() < 1e-12);
        assert!(g.interval[0] <= g.gain && g.gain <= g.interval[1]);
        assert!(p.gain_over_appearance.is_none());
        // Geometry alone: the same queries, each the room of the largest `r_r · r_q`.
        let g = report.row(Method::Geometry, k as usize, None).unwrap();
        assert_eq!(g.queries, e.queries, "K = {k}: geometry's queries");
        let correct = (g.accuracy * g.queries as f64).round() as usize;
        let [lo, hi] = e.geometry_correct;

        assert!(
            lo <= correct && correct <= hi,
            "K = {k}: geometry alone {correct} correct, the protocol {lo} to {hi}"
        );
        assert_eq!(g.used_geometry, 0);
    }
    assert!(
        with_geometry > 0,
        "no query at any K was decided by geometry"
    );
    assert!(
        of_missing_rooms > 0,
        "no query at any K was of a left-out room"
    );
}

#[test]
fn evaluation_equals_the_release_protocol_computed_independently() {
    equals_the_protocol(Scope::All);
}

#[test]
fn building_scope_equals_the_protocol_within_each_building() {
    equals_the_protocol(Scope::Building);
}

#[test]
fn left_out_rooms_and_queries_are_counted() {
    let enc = encoders(Device::flex());
    let scenes = scenes();
    let report = engine(&enc, &scenes, vec![1], vec![Method::Appearance], Scope::All);
    let row = report.row(Method::Appearance, 1, None).unwrap();
    let total: usize = scenes.iter().map(|s| s.queries.len()).sum();
    let s = &report.skipped;
    assert_eq!(
        row.queries + s.queries_few_objects.len(),
        total,
        "every query is asked or left out for its few objects"
    );
    assert_eq!(row.skipped, s.queries_few_objects.len());
    assert_eq!(row.room_missing, s.queries_room_missing.len());
    // Every room left out at K = 1 accounts for the queries of that room.
    for (_, room) in &s.queries_room_missing {
        assert!(s.rooms.iter().any(|(_, r, _)| r == room), "{room}");
    }
    // A query of a left-out room is never answered correctly: the correct ones are at most the
    // others.
    let correct = (row.accuracy * row.queries as f64).round() as usize;
    assert!(correct <= row.queries - row.room_missing);
}

/// Decisions and PR-AUC identical on flex and on ndarray and wgpu where this build has them
/// (only built where there is another device to compare with).
#[cfg(any(feature = "ndarray", feature = "wgpu"))]
#[test]
fn results_agree_across_devices() {
    let scenes = scenes();
    let methods = vec![Method::Airloc, Method::Appearance, Method::NetvladMean];
    let run = |d: Device, m: Vec<Method>| engine(&encoders(d), &scenes, vec![1, 3], m, Scope::All);
    let flex = run(Device::flex(), methods.clone());
    let mut others = Vec::new();
    if let Some(nd) = ndarray() {
        others.push(("ndarray", run(nd, methods.clone())));
    }
    if let Some(w) = wgpu() {
        others.push(("wgpu", run(w, methods)));
    }
    assert!(
        !others.is_empty() || cfg!(not(feature = "ndarray")),
        "no device compared"
    );
    for (name, other) in &others {
        assert_eq!(flex.results.len(), other.results.len());
        for (a, b) in flex.results.iter().zip(&other.results) {
            assert_eq!((&a.method, a.k), (&b.method, b.k));
            assert_eq!(
                a.accuracy, b.accuracy,
                "{name}: {} K={} accuracy",
                a.method, a.k
            );
            assert_eq!(
                a.used_geometry, b.used_geometry,
                "{name}: {} K={}",
                a.method, a.k
            );
            let err = (a.pr_auc - b.pr_auc).abs();
            eprintln!("{name}: {} K={} PR-AUC differs by {err:.2e}", a.method, a.k);
            // Measured 0 on ndarray and on Mesa's wgpu: scores differ by 1e-6 at most, and one
            // pair crossing a threshold would move the area by far more than this.
            assert!(err <= 1e-9);
        }
    }
}

/// Scenes on worker threads merge into the single thread's report: every row, curve, paired
/// gain and skip, in order, under both scopes.
#[test]
fn evaluation_on_threads_gives_the_single_threads_report() {
    let enc = encoders(Device::flex());
    let scenes = scenes();
    assert!(scenes.len() >= 2, "the fixture needs two scenes to split");
    for scope in Scope::ALL {
        let report = |threads| {
            let opts = EvalOptions {
                scope,
                ks: vec![1, 2],
                methods: Method::available(&enc),
                ensembles: Ensemble::grid(&[0.1, 0.5], &[10.0, 1.0]),
                threads: Some(threads),
                ..EvalOptions::default()
            };
            let r = evaluate(&enc, &scenes, &opts, &|_, _| {}).expect("evaluation runs");
            serde_json::to_value((&r.results, &r.skipped, &r.scenes)).expect("serializes")
        };
        let one = report(1);
        assert_eq!(one, report(2), "{scope:?}: 2 threads");
        assert_eq!(one, report(8), "{scope:?}: more threads than scenes");
    }
}

/// An ensemble named twice is evaluated once: its row counts each query once, as when named
/// once (results are keyed by the ensemble itself).
#[test]
fn an_ensemble_given_twice_counts_its_queries_once() {
    let enc = encoders(Device::flex());
    let scenes = scenes();
    let report = |ensembles: Vec<Ensemble>| {
        let opts = EvalOptions {
            methods: vec![Method::Airloc, Method::Appearance],
            ensembles,
            threads: Some(1),
            ..EvalOptions::default()
        };
        evaluate(&enc, &scenes, &opts, &|_, _| {}).expect("evaluation runs")
    };
    let paper = Ensemble::default();
    let once = report(vec![paper]);
    let twice = report(vec![
        paper,
        Ensemble {
            t_diff: 0.5,
            w: 1.0,
        },
        paper,
    ]);
    let row = |r: &Report| {
        let row = r
            .row(Method::Airloc, 1, Some(paper))
            .expect("the airloc row");
        (row.queries, row.accuracy, row.used_geometry)
    };
    assert!(row(&once).0 > 0);
    assert_eq!(row(&once), row(&twice));
    assert_eq!(
        twice
            .results
            .iter()
            .filter(|r| r.method == "airloc")
            .count(),
        2,
        "one row per distinct ensemble"
    );
}

/// `geometry` ranks a building's rooms by `r_r · r_q` alone: for every query, every room's score
/// is the dot product of the embeddings computed independently (to f32's reach), best first.
#[test]
fn geometry_alone_scores_rooms_by_their_embeddings() {
    let enc = encoders(Device::flex());
    let scenes = scenes();
    let db = airloc_infer::RoomDatabase::build(&enc, &scenes, 1, Method::Geometry.wants()).unwrap();
    let mut checked = 0;
    for s in &scenes {
        let rooms: Vec<(String, Vec<f64>)> = s
            .rooms
            .iter()
            .map(|r| {
                let img = &r.images.iter().find(|(i, _)| *i == 0).unwrap().1;
                reference_place(&enc, &s.room_key(&r.name), &[img])
            })
            .filter(|p| p.objects.len() > 4)
            .map(|p| (p.key.clone(), geometry_embedding(&enc, &p)))
            .collect();
        for q in &s.queries {
            let place = reference_place(&enc, &q.room_key, &[&q.image]);
            if place.objects.len() <= 4 {
                continue;
            }
            let got = airloc_infer::locate(
                &db,
                &enc,
                std::slice::from_ref(&q.image),
                Method::Geometry,
                Ensemble::default(),
                Some(&s.scene),
            )
            .unwrap();
            assert_eq!(got.ranked.len(), rooms.len());
            assert!(!got.used_geometry && got.gap.is_none());
            let qg = geometry_embedding(&enc, &place);
            for (i, r) in got.ranked.iter().enumerate() {
                let (_, rg) = rooms.iter().find(|(k, _)| *k == r.room).unwrap();
                let dot: f64 = rg.iter().zip(&qg).map(|(a, b)| a * b).sum();
                assert!(
                    (r.raw as f64 - dot).abs() <= GEOMETRY_TIE && r.score == r.raw,
                    "{}: room {} scored {} against {dot}",
                    q.image.name,
                    r.room,
                    r.raw
                );
                if i > 0 {
                    assert!(got.ranked[i - 1].raw >= r.raw, "best first");
                }
            }
            checked += 1;
        }
    }
    assert!(checked > 0);
}
