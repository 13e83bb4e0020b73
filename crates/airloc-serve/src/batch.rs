//! Micro-batching: queries that arrive together are relocalized as one batch (one NetVLAD
//! call over all their objects, one pass over each building's rooms per run of queries), so
//! throughput grows with load. The queue is bounded: past it a query is refused at once.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use airloc_infer::{Encoders, Located, Query, locate_batch};
use tokio::sync::oneshot;

use crate::metrics::Metrics;
use crate::store::Store;

/// How queries are batched.
#[derive(Debug, Clone, Copy)]
pub struct BatchOptions {
    /// Queries waiting beyond the one being answered; past it: 503.
    pub queue: usize,
    /// Queries in one batch at most.
    pub max_batch: usize,
    /// How long a batch waits for more queries after its first (zero: it takes what is
    /// queued and goes).
    pub wait: Duration,
    /// Threads answering batches.
    pub workers: usize,
}

impl Default for BatchOptions {
    fn default() -> Self {
        BatchOptions {
            queue: 256,
            max_batch: 32,
            wait: Duration::ZERO,
            workers: 1,
        }
    }
}

/// An answer with how it was made.
pub(crate) struct Answer {
    pub(crate) located: Result<Located, airloc_infer::InferError>,
    pub(crate) queue: Duration,
    pub(crate) compute: Duration,
    pub(crate) batch: usize,
}

struct Job {
    query: Query,
    enqueued: Instant,
    reply: oneshot::Sender<Answer>,
}

/// The queue of queries and the threads that answer them.
pub(crate) struct Batcher {
    tx: SyncSender<Job>,
    depth: Arc<AtomicUsize>,
}

/// The queue is full.
#[derive(Debug)]
pub(crate) struct Busy;

impl Batcher {
    pub(crate) fn start(
        opts: BatchOptions,
        store: Arc<Store>,
        enc: Arc<Encoders>,
        metrics: Arc<Metrics>,
    ) -> Batcher {
        let (tx, rx) = sync_channel::<Job>(opts.queue.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let depth = Arc::new(AtomicUsize::new(0));
        for w in 0..opts.workers.max(1) {
            let (rx, store, enc, metrics, depth) = (
                rx.clone(),
                store.clone(),
                enc.clone(),
                metrics.clone(),
                depth.clone(),
            );
            let spawned = std::thread::Builder::new()
                .name(format!("airloc-batch-{w}"))
                .spawn(move || work(&rx, opts, &store, &enc, &metrics, &depth));
            if let Err(e) = spawned {
                tracing::error!("cannot start batch worker {w}: {e}");
            }
        }
        Batcher { tx, depth }
    }

    /// Queue `query`; the answer comes on the receiver. `Err(Busy)` when the queue is full.
    pub(crate) fn submit(&self, query: Query) -> Result<oneshot::Receiver<Answer>, Busy> {
        let (reply, rx) = oneshot::channel();
        self.depth.fetch_add(1, Ordering::SeqCst);
        let job = Job {
            query,
            enqueued: Instant::now(),
            reply,
        };
        match self.tx.try_send(job) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.depth.fetch_sub(1, Ordering::SeqCst);
                Err(Busy)
            }
        }
    }

    /// Queries waiting or being answered.
    pub(crate) fn depth(&self) -> usize {
        self.depth.load(Ordering::SeqCst)
    }
}

/// Take the next batch: block for one query, then what is queued, waiting up to `wait` for
/// more while there is room.
fn next_batch(rx: &Mutex<Receiver<Job>>, opts: BatchOptions) -> Option<Vec<Job>> {
    let rx = match rx.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    let first = rx.recv().ok()?;
    let mut jobs = vec![first];
    let deadline = Instant::now() + opts.wait;
    while jobs.len() < opts.max_batch.max(1) {
        match rx.try_recv() {
            Ok(j) => {
                jobs.push(j);
                continue;
            }
            Err(_) if opts.wait.is_zero() => break,
            Err(_) => {}
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        match rx.recv_timeout(left) {
            Ok(j) => jobs.push(j),
            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
        }
    }
    Some(jobs)
}

fn work(
    rx: &Mutex<Receiver<Job>>,
    opts: BatchOptions,
    store: &Store,
    enc: &Encoders,
    metrics: &Metrics,
    depth: &AtomicUsize,
) {
    while let Some(jobs) = next_batch(rx, opts) {
        let start = Instant::now();
        let snap = store.current();
        let queries: Vec<Query> = jobs.iter().map(|j| j.query.clone()).collect();
        let answers = locate_batch(&snap.db, enc, &queries);
        let compute = start.elapsed();
        let n = jobs.len();
        metrics.batch(n);
        for (job, located) in jobs.into_iter().zip(answers) {
            depth.fetch_sub(1, Ordering::SeqCst);
            // A client that went away no longer waits for its answer.
            let _ = job.reply.send(Answer {
                located,
                queue: start.saturating_duration_since(job.enqueued),
                compute,
                batch: n,
            });
        }
    }
}
