//! A service on the fixtures, on a real socket: the parity weights, the reloc110-mini rooms.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use airloc_data::scene::SceneData;
use airloc_infer::methods::wants_of;
use airloc_infer::{Encoders, Method, RoomDatabase};
use airloc_model::Device;
use airloc_serve::client::{Client, Reply};
use airloc_serve::{ServeOptions, Service};

pub const TOKEN: &str = "a-test-token-of-some-length";

pub fn encoders() -> Encoders {
    let p = airloc_testkit::parity();
    Encoders::load(
        Device::flex(),
        &p.join("netvlad.pth"),
        Some(&p.join("geometry_dataparallel.pth")),
        Some(&p.join("gcn_small.pth")),
    )
    .expect("the parity weights load")
}

pub fn scenes() -> Vec<SceneData> {
    let root = airloc_testkit::reloc_mini();
    airloc_data::reloc::scenes(&root)
        .expect("the fixture's scenes")
        .iter()
        .map(|(_, s)| SceneData::read_release(&root, s).expect("reloc110-mini reads"))
        .collect()
}

/// A K = 1 database of `scenes` for every method the weights allow, written to `path`.
pub fn write_db(scenes: &[SceneData], path: &Path) -> RoomDatabase {
    let enc = encoders();
    let db = RoomDatabase::build(&enc, scenes, 1, wants_of(&Method::available(&enc)))
        .expect("db builds");
    db.save(path).expect("db saves");
    db
}

/// A service running on its own runtime until dropped.
pub struct Running {
    pub addr: SocketAddr,
    pub service: Arc<Service>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Running {
    pub fn client(&self) -> Client {
        Client::connect(self.addr).expect("connects")
    }

    pub fn post(&self, path: &str, token: Option<&str>, body: &serde_json::Value) -> Reply {
        self.client()
            .json("POST", path, token, body)
            .expect("answers")
    }

    pub fn get(&self, path: &str) -> Reply {
        self.client()
            .request("GET", path, &[], &[])
            .expect("answers")
    }
}

pub fn options() -> ServeOptions {
    ServeOptions {
        token: Some(TOKEN.into()),
        ..ServeOptions::default()
    }
}

/// Serve `dbs` with `options` on a free port.
pub fn start(dbs: Vec<PathBuf>, options: ServeOptions, superpoint: bool) -> Running {
    let extractor = superpoint.then(|| {
        airloc_infer::extract::Extractor::load(
            &airloc_testkit::parity().join("superpoint_dataparallel.pth"),
            airloc_model::superpoint::ExtractOptions::new(),
            Device::flex(),
        )
        .expect("SuperPoint loads")
    });
    let service = Service::new(dbs, encoders(), extractor, options).expect("the service starts");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (tx, rx) = std::sync::mpsc::channel();
    let s = service.clone();
    let thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("a runtime");
        rt.block_on(async move {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("binds");
            tx.send(l.local_addr().expect("an address")).expect("told");
            airloc_serve::serve(l, s, async {
                let _ = stopped.await;
            })
            .await
            .expect("serves");
        });
    });
    let addr = rx.recv().expect("the service's address");
    Running {
        addr,
        service,
        stop: Some(stop),
        thread: Some(thread),
    }
}

/// The JSON of a query of one image.
pub fn query_json(
    image: &airloc_data::reloc::ImageObjects,
    compact: bool,
    extra: serde_json::Value,
) -> serde_json::Value {
    let img = if compact {
        airloc_serve::api::ImageJson::compact(image)
    } else {
        airloc_serve::api::ImageJson::of(image)
    };
    let mut v = serde_json::json!({ "images": [img] });
    if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
        o.extend(e);
    }
    v
}

/// Two databases hold the same rooms, every tensor to the bit ([`RoomDatabase::difference`]).
pub fn assert_same_database(got: &RoomDatabase, want: &RoomDatabase, what: &str) {
    if let Some(d) = got.difference(want) {
        panic!("{what}: {d}");
    }
}
