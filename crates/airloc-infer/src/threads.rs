//! Independent jobs (scenes, encoders) on a few worker threads, results in job order.

use std::sync::atomic::{AtomicUsize, Ordering};

use airloc_model::{Device, Engine};

/// Worker threads by default: the cores on CPU devices (each job keeps about one busy), one
/// elsewhere.
pub fn for_device(device: &Device) -> usize {
    if Engine::for_device(device) == Engine::Host {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        1
    }
}

/// `f(0)`, …, `f(n - 1)` on `threads` threads, each taking the next index; the results in
/// index order, or the error of the lowest index that failed. A panic in `f` is raised here.
pub fn on_threads<T: Send, E: Send>(
    n: usize,
    threads: usize,
    f: impl Fn(usize) -> Result<T, E> + Sync,
) -> Result<Vec<T>, E> {
    if threads <= 1 || n <= 1 {
        return (0..n).map(f).collect();
    }
    let next = AtomicUsize::new(0);
    let mut done: Vec<(usize, Result<T, E>)> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads.min(n))
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= n {
                            break mine;
                        }
                        mine.push((i, f(i)));
                    }
                })
            })
            .collect();
        let mut all = Vec::with_capacity(n);
        for w in workers {
            match w.join() {
                Ok(mine) => all.extend(mine),
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
        all
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    use super::on_threads;

    #[test]
    fn results_come_in_index_order_and_the_first_error_wins() {
        for threads in [1, 2, 7] {
            let squares = on_threads(20, threads, |i| Ok::<_, String>(i * i)).unwrap();
            assert_eq!(squares, (0..20).map(|i| i * i).collect::<Vec<_>>());
            let err = on_threads(20, threads, |i| if i % 5 == 3 { Err(i) } else { Ok(i) });
            assert_eq!(err, Err(3), "{threads} threads");
        }
    }
}
