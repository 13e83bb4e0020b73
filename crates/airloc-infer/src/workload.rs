//! Relocalization's benchmark workloads, for `cargo bench` and `airloc bench` alike (beside the
//! model's in `airloc_model::workload`): random objects, freshly initialised encoders at the
//! release's widths, databases of N rooms, `locate` against them. The cost of every stage
//! depends on sizes only, not on the weights' values.

use airloc_data::assemble::{Place, assemble_place};
use airloc_data::reloc::{DESC_DIM, ImageObjects, RawObject};
use airloc_model::workload::{Case, Lcg, Work};
use airloc_model::{Device, GeometryConfig, NetVladConfig};

use crate::kernel::{RoomObjects, room_max_dots_on_cores};
use crate::places::Wants;
use crate::{
    Encoders, Ensemble, Method, Query, Result, RoomDatabase, SceneDatabase, locate, locate_batch,
};

/// Keypoints per object in every workload.
pub(crate) const KEYPOINTS: usize = 60;

/// An image of `z` objects with 60 keypoints each: unit descriptors, positions in 1080 x 1920.
pub fn image(rng: &mut Lcg, z: usize, name: String) -> ImageObjects {
    let objects = (0..z)
        .map(|o| {
            let mut descs = Vec::with_capacity(KEYPOINTS * DESC_DIM);
            for _ in 0..KEYPOINTS {
                let d: Vec<f32> = (0..DESC_DIM).map(|_| rng.next() - 0.5).collect();
                let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                descs.extend(d.iter().map(|v| v / n));
            }
            let (cy, cx) = (rng.next() * 1000.0, rng.next() * 1800.0);
            let points = (0..KEYPOINTS)
                .map(|_| [cy + rng.next() * 80.0, cx + rng.next() * 120.0])
                .collect();
            RawObject {
                id: o.to_string(),
                points,
                descs,
            }
        })
        .collect();
    ImageObjects { name, objects }
}

/// NetVLAD from random centroids and a fresh geometry module, release widths, on `device`.
pub fn encoders(device: Device) -> Result<Encoders> {
    let mut rng = Lcg(99);
    let centroids: Vec<f32> = (0..32 * DESC_DIM).map(|_| rng.next() - 0.5).collect();
    let netvlad = NetVladConfig::new().init_from_centroids(&centroids, &device)?;
    let geometry = GeometryConfig::new().init(&device);
    Ok(Encoders::new(device, netvlad, Some(geometry), None))
}

/// A one-building database of `rooms` rooms, one image of `z` objects each, geometry included.
pub fn database(enc: &Encoders, rooms: usize, z: usize) -> Result<RoomDatabase> {
    let mut rng = Lcg(rooms as u64 * 31 + z as u64);
    let images: Vec<ImageObjects> = (0..rooms)
        .map(|r| image(&mut rng, z, format!("room{r}/0")))
        .collect();
    let places: Vec<Place> = images
        .iter()
        .enumerate()
        .map(|(r, img)| assemble_place(&format!("bench_b_room{r}"), &[img], vec![0]))
        .collect();
    let wants = Wants {
        geometry: true,
        ..Wants::default()
    };
    let scene = SceneDatabase::from_places(enc, "bench", "b", &places, &[], wants)?;
    Ok(RoomDatabase {
        k: 1,
        fingerprints: enc.fingerprints().clone(),
        wants,
        scenes: vec![scene],
        calibration: None,
    })
}

/// One core reading a database of `rooms` rooms of `z` objects as the host kernel lays it out
/// (random unit rows at NetVLAD's width, 8,192) against one query object: the stream of the
/// database where nothing else bounds it. `rooms` over its time is how many rooms a second one
/// core reads.
pub fn stream_case(rooms: usize, z: usize) -> Case<'static> {
    let config = NetVladConfig::new();
    let dim = config.clusters * config.dim;
    let mut rng = Lcg(3);
    let rows = rng.values(rooms * z * dim, 1.0);
    let offsets: Vec<usize> = (0..=rooms).map(|r| r * z).collect();
    let objects = RoomObjects::new(&rows, dim, &offsets);
    drop(rows);
    let mut query = Lcg(4).values(dim, 1.0);
    airloc_model::host::unit_rows(&mut query, dim);
    let n = (rooms * z) as f64;
    Case::new(
        format!("stream_one_core/{rooms}rooms_{z}objects"),
        format!("the database read by one core, {rooms} rooms (one query object)"),
        move || {
            let _ = room_max_dots_on_cores(&objects, &query, 1);
        },
    )
    .with_work(Work {
        flops: 2.0 * n * dim as f64,
        bytes: 4.0 * n * dim as f64,
    })
}

/// Queries in the batch case of [`locate_cases`], as many as the service batches at most.
pub(crate) const BATCH: usize = 32;

/// `locate` with the `airloc` method, one query image of `z` objects against `db` (of `rooms`
/// rooms of `z` objects): the appearance gap clear (no geometry), and geometry asked; and
/// `locate_batch` of `BATCH` such queries, gap clear (one pass over the database).
pub fn locate_cases<'a>(
    enc: &'a Encoders,
    db: &'a RoomDatabase,
    rooms: usize,
    z: usize,
) -> Vec<Case<'a>> {
    let query = image(&mut Lcg(7), z, "query".into());
    let w = Ensemble::default().w;
    // The query's objects through NetVLAD, then their products with every room object (read
    // once); with geometry, the query's embedding and a product with every room's.
    let (objects, dim) = ((rooms * z) as f64, enc.netvlad().output_dim() as f64);
    let nout = GeometryConfig::new().nout as f64;
    let appearance = Work::netvlad(z * KEYPOINTS).then(Work {
        flops: 2.0 * z as f64 * objects * dim,
        bytes: 4.0 * objects * dim,
    });
    let geometry = Work::geometry(z).then(Work {
        flops: 2.0 * rooms as f64 * nout,
        bytes: 4.0 * rooms as f64 * nout,
    });
    [
        ("locate_clear", "gap clear", -1.0f32, appearance),
        (
            "locate_with_geometry",
            "geometry needed",
            f32::INFINITY,
            appearance.then(geometry),
        ),
    ]
    .into_iter()
    .map(|(id, label, t_diff, work)| {
        let query = query.clone();
        let ens = Ensemble { t_diff, w };
        Case::new(
            format!("{id}/{rooms}rooms_{z}objects"),
            format!("locate, {rooms} rooms, {label}"),
            move || {
                let _ = locate(
                    db,
                    enc,
                    std::slice::from_ref(&query),
                    Method::Airloc,
                    ens,
                    None,
                );
            },
        )
        .with_work(work)
    })
    .chain(std::iter::once({
        let mut rng = Lcg(11);
        let queries: Vec<Query> = (0..BATCH)
            .map(|i| Query {
                images: vec![image(&mut rng, z, format!("query{i}"))],
                method: Method::Airloc,
                ensemble: Ensemble { t_diff: -1.0, w },
                scene: None,
                matches: false,
            })
            .collect();
        // Each query's NetVLAD and products; the database and the weights read once.
        let n = BATCH as f64;
        let one = Work::netvlad(z * KEYPOINTS);
        let work = Work {
            flops: n * (one.flops + 2.0 * z as f64 * objects * dim),
            bytes: one.bytes + 4.0 * objects * dim,
        };
        Case::new(
            format!("locate_batch{BATCH}/{rooms}rooms_{z}objects"),
            format!("locate, {rooms} rooms, a batch of {BATCH} queries, gap clear"),
            move || {
                let _ = locate_batch(db, enc, &queries);
            },
        )
        .with_work(work)
    }))
    .collect()
}
