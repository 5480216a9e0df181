//! A small pool of persistent worker threads that a planner owns: [`Pool::run`] runs one
//! job on the calling thread and every worker at once and returns when all have finished,
//! so the job may borrow the caller's data (like `std::thread::scope`, without spawning
//! threads per call or allocating). Idle workers spin briefly before they sleep, so that
//! back-to-back jobs (CEM's iterations, consecutive plans) start without a wake-up.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle worker (or the caller waiting for the workers) spins before it
/// sleeps.
const SPIN: Duration = Duration::from_micros(200);

/// The job of one [`Pool::run`], its lifetime erased: `run` waits for every worker to be
/// done with it before it returns.
#[derive(Clone, Copy)]
struct Job(*const (dyn Fn(usize) + Sync));

// SAFETY: the pointee is `Sync`, and `Pool::run` keeps it alive while workers use it.
unsafe impl Send for Job {}

struct Shared {
    /// Incremented (under `lock`) for every job.
    epoch: AtomicU64,
    /// Workers yet to finish the current job.
    pending: AtomicUsize,
    quit: AtomicBool,
    job: Mutex<Option<Job>>,
    lock: Mutex<()>,
    wake: Condvar,
    done: Condvar,
}

/// `threads − 1` workers beside the calling thread.
pub(crate) struct Pool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Pool({} workers)", self.workers.len())
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Pool {
    /// A pool for `threads` threads in all (the caller and `threads − 1` workers). A
    /// worker that cannot be spawned is left out; the caller always takes part.
    pub(crate) fn new(threads: usize) -> Pool {
        let shared = Arc::new(Shared {
            epoch: AtomicU64::new(0),
            pending: AtomicUsize::new(0),
            quit: AtomicBool::new(false),
            job: Mutex::new(None),
            lock: Mutex::new(()),
            wake: Condvar::new(),
            done: Condvar::new(),
        });
        let workers = (1..threads.max(1))
            .filter_map(|id| {
                let shared = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("mbmpc-planner-{id}"))
                    .spawn(move || worker(&shared, id))
                    .ok()
            })
            .collect();
        Pool { shared, workers }
    }

    /// Threads a job runs on (the caller included).
    pub(crate) fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Runs `job(i)` on every thread `i` of the pool (0 is the caller) and returns when
    /// all calls have returned.
    pub(crate) fn run(&self, job: &(dyn Fn(usize) + Sync)) {
        if self.workers.is_empty() {
            job(0);
            return;
        }
        let sh = &*self.shared;
        // SAFETY (of the erased lifetime): `Wait` below does not let this function
        // return, or unwind, before every worker has finished the job.
        let erased: &'static (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(job) };
        *lock(&sh.job) = Some(Job(erased));
        sh.pending.store(self.workers.len(), Ordering::Release);
        {
            let _g = lock(&sh.lock);
            sh.epoch.fetch_add(1, Ordering::AcqRel);
            sh.wake.notify_all();
        }
        struct Wait<'a>(&'a Shared);
        impl Drop for Wait<'_> {
            fn drop(&mut self) {
                let sh = self.0;
                let start = Instant::now();
                while sh.pending.load(Ordering::Acquire) != 0 && start.elapsed() < SPIN {
                    std::hint::spin_loop();
                }
                let mut g = lock(&sh.lock);
                while sh.pending.load(Ordering::Acquire) != 0 {
                    g = sh.done.wait(g).unwrap_or_else(|e| e.into_inner());
                }
                drop(g);
                *lock(&sh.job) = None;
            }
        }
        let _wait = Wait(sh);
        job(0);
    }
}

fn worker(sh: &Shared, id: usize) {
    let mut seen = 0u64;
    loop {
        // Wait for a new job: spin a little, then sleep.
        let start = Instant::now();
        while sh.epoch.load(Ordering::Acquire) == seen
            && !sh.quit.load(Ordering::Acquire)
            && start.elapsed() < SPIN
        {
            std::hint::spin_loop();
        }
        {
            let mut g = lock(&sh.lock);
            while sh.epoch.load(Ordering::Acquire) == seen && !sh.quit.load(Ordering::Acquire) {
                g = sh.wake.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        if sh.quit.load(Ordering::Acquire) {
            return;
        }
        seen = sh.epoch.load(Ordering::Acquire);
        let job = *lock(&sh.job);
        if let Some(Job(f)) = job {
            // SAFETY: `Pool::run` keeps the job alive until `pending` reaches zero.
            let f = unsafe { &*f };
            // A panicking job must still count as done, or `run` would wait forever.
            let _ = catch_unwind(AssertUnwindSafe(|| f(id)));
        }
        if sh.pending.fetch_sub(1, Ordering::AcqRel) == 1 {
            let _g = lock(&sh.lock);
            sh.done.notify_all();
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        {
            let _g = lock(&self.shared.lock);
            self.shared.quit.store(true, Ordering::Release);
            self.shared.wake.notify_all();
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_thread_runs_the_job_once_per_call() {
        let pool = Pool::new(3);
        assert_eq!(pool.threads(), 3);
        let counts: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        for round in 1..=50 {
            pool.run(&|i| {
                counts[i].fetch_add(1, Ordering::Relaxed);
            });
            for c in &counts {
                assert_eq!(c.load(Ordering::Relaxed), round);
            }
        }
    }

    #[test]
    fn a_sleeping_pool_wakes_up() {
        let pool = Pool::new(2);
        std::thread::sleep(SPIN * 5);
        let hits = AtomicUsize::new(0);
        pool.run(&|_| {
            hits.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(hits.load(Ordering::Relaxed), 2);
    }
}
