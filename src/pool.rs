//! The worker pool: CPU-bound jobs run on dedicated OS threads, never on the async executor
//! (STYLE.md, principle 8), behind a bounded queue that refuses at once when full.
//!
//! Admission rule: a job is accepted while fewer than `workers + queue` jobs are waiting or
//! running, so `queue = 0` still accepts work for an idle worker. A refused job is [`SubmitError::Full`]: the caller
//! answers 503 / `RESOURCE_EXHAUSTED` instead of letting the request hang.
//!
//! A later job of work already admitted ([`WorkerPool::submit_next`]: a request's next stage)
//! is never refused for a full queue, and waits ahead of the new jobs: work once started is
//! finished before new work starts, so an overload sheds whole requests instead of half-done
//! ones. Such jobs are bounded by the work admitted, one at a time per request in flight (a
//! lap-time request's starts a few at once) by the caller's rule. A job in capacity the
//! caller reserved and bounds itself ([`WorkerPool::submit_reserved`]: a sweep's chunk, under
//! the sweep slots) is not refused for a full queue either, and waits in order with the new
//! jobs: the queue's bound is the single requests', not the sweeps'.
//!
//! A job that panics is caught on its worker ([`std::panic::catch_unwind`]); the caller gets
//! [`JobPanicked`] and the worker goes on with the next job.

use std::collections::VecDeque;
use std::future::Future;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::pin::Pin;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::task::{Context, Poll};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

/// A job runs, then hands back the delivery of its result, which the worker calls only after
/// freeing the job's slot: whoever sees the result can submit again at once.
type Job = Box<dyn FnOnce() -> Deliver + Send + 'static>;
type Deliver = Box<dyn FnOnce() + Send + 'static>;

/// Why a job was not admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubmitError {
    /// Every worker is busy and the queue is full: retry later.
    Full,
    /// The pool is shutting down and takes no new work.
    ShutDown,
}

/// Which rule admits a job ([`WorkerPool::submit`], [`WorkerPool::submit_reserved`],
/// [`WorkerPool::submit_next`]).
#[derive(Debug, Clone, Copy)]
enum Admission {
    /// While the queue has room, behind every job waiting.
    New,
    /// Past a full queue, behind every job waiting.
    Reserved,
    /// Past a full queue, ahead of the new jobs waiting.
    Next,
}

/// The job panicked; the payload is dropped on purpose (no internals reach a client).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobPanicked;

#[derive(Default)]
struct Queue {
    /// New jobs, in order.
    jobs: VecDeque<Job>,
    /// Later jobs of admitted work ([`WorkerPool::submit_next`]), in order, run before `jobs`.
    next: VecDeque<Job>,
    running: usize,
    /// The most jobs admitted at once (queued or running), for [`WorkerPool::most_admitted`].
    most: usize,
    closed: bool,
    /// Worker threads that have not returned yet.
    alive: usize,
}

struct Shared {
    queue: Mutex<Queue>,
    wake: Condvar,
    /// Signalled by each worker thread as it returns, for [`WorkerPool::join_within`].
    exited: Condvar,
    capacity: usize,
    workers: usize,
}

impl Queue {
    /// Jobs admitted but not yet picked up by a worker.
    fn waiting(&self) -> usize {
        self.jobs.len() + self.next.len()
    }
}

impl Shared {
    fn admits(&self, q: &Queue) -> bool {
        !q.closed && q.waiting() + q.running < self.capacity + self.workers
    }

    fn lock(&self) -> MutexGuard<'_, Queue> {
        // Jobs run outside the lock and panics are caught, so poisoning cannot happen; recover
        // anyway rather than take the service down.
        self.queue.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A fixed set of worker threads with a bounded queue.
pub struct WorkerPool {
    shared: Arc<Shared>,
    workers: usize,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool")
            .field("workers", &self.workers)
            .field("queue", &self.shared.capacity)
            .field("queued", &self.queued())
            .finish()
    }
}

impl WorkerPool {
    /// Start `workers` threads (at least 1) admitting at most `queue` waiting jobs.
    pub fn new(workers: usize, queue: usize) -> WorkerPool {
        let workers = workers.max(1);
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue {
                alive: workers,
                ..Queue::default()
            }),
            wake: Condvar::new(),
            exited: Condvar::new(),
            capacity: queue,
            workers,
        });
        let threads = (0..workers)
            .map(|i| {
                let shared = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("raceline-worker-{i}"))
                    .spawn(move || worker_loop(&shared))
                    .expect("spawning a worker thread")
            })
            .collect();
        WorkerPool {
            shared,
            workers,
            threads: Mutex::new(threads),
        }
    }

    /// Number of worker threads.
    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Queue bound: jobs that may wait while every worker is busy.
    pub fn capacity(&self) -> usize {
        self.shared.capacity
    }

    /// Jobs admitted but not yet picked up by a worker.
    pub fn queued(&self) -> usize {
        self.shared.lock().waiting()
    }

    /// Jobs running now.
    pub fn running(&self) -> usize {
        self.shared.lock().running
    }

    /// Workers with nothing to do now: neither running a job nor with one queued for them.
    pub fn idle(&self) -> usize {
        let q = self.shared.lock();
        self.workers.saturating_sub(q.running + q.waiting())
    }

    /// The most jobs that were admitted at once (queued or running) since the pool started.
    pub fn most_admitted(&self) -> usize {
        self.shared.lock().most
    }

    /// Whether a new job submitted now would be admitted ([`WorkerPool::submit`]).
    pub fn has_room(&self) -> bool {
        self.shared.admits(&self.shared.lock())
    }

    /// Admit `job`, or refuse it at once. The returned handle resolves to its result.
    pub fn submit<T, F>(&self, job: F) -> Result<JobHandle<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        self.enqueue(job, Admission::New)
    }

    /// Admit `job`, in capacity the caller reserved and bounds itself (a sweep's chunk, under
    /// the sweep slots), past a full queue: it waits in order with the new jobs. Refused only
    /// once the pool is closed.
    pub fn submit_reserved<T, F>(&self, job: F) -> Result<JobHandle<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        self.enqueue(job, Admission::Reserved)
    }

    /// Admit `job`, a later job of work already admitted (the next stage of a request whose
    /// first job was), past a full queue: it runs before every new job waiting, after the
    /// later jobs submitted before it. Refused only once the pool is closed.
    pub fn submit_next<T, F>(&self, job: F) -> Result<JobHandle<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        self.enqueue(job, Admission::Next)
    }

    fn enqueue<T, F>(&self, job: F, admission: Admission) -> Result<JobHandle<T>, SubmitError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let (tx, rx) = oneshot::channel();
        let boxed: Job = Box::new(move || {
            let result = catch_unwind(AssertUnwindSafe(job)).map_err(|_| JobPanicked);
            Box::new(move || {
                // The receiver may be gone (client disconnected); the result is then dropped.
                let _ = tx.send(result);
            })
        });
        let mut q = self.shared.lock();
        if q.closed {
            return Err(SubmitError::ShutDown);
        }
        match admission {
            Admission::New if !self.shared.admits(&q) => return Err(SubmitError::Full),
            Admission::New | Admission::Reserved => q.jobs.push_back(boxed),
            Admission::Next => q.next.push_back(boxed),
        }
        q.most = q.most.max(q.waiting() + q.running);
        drop(q);
        self.shared.wake.notify_one();
        Ok(JobHandle { rx })
    }

    /// Stop admitting jobs; workers finish what was admitted and exit. Idempotent.
    pub fn close(&self) {
        self.shared.lock().closed = true;
        self.shared.wake.notify_all();
    }

    /// [`close`](Self::close), then wait for every worker thread to exit (blocking).
    pub fn join(&self) {
        self.close();
        let threads = std::mem::take(&mut *self.threads.lock().unwrap_or_else(|e| e.into_inner()));
        for t in threads {
            let _ = t.join();
        }
    }

    /// [`close`](Self::close), then wait at most `timeout` for every worker thread to exit
    /// (blocking). `false` if some were still running a job at the deadline: they are left to
    /// finish or to die with the process, so a shutdown never waits past its deadline.
    pub fn join_within(&self, timeout: Duration) -> bool {
        self.close();
        let deadline = Instant::now() + timeout;
        let mut q = self.shared.lock();
        while q.alive > 0 {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            q = self
                .shared
                .exited
                .wait_timeout(q, left)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        drop(q);
        // Every worker has left its loop: these joins return at once.
        self.join();
        true
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        self.close();
    }
}

fn worker_loop(shared: &Shared) {
    loop {
        let job = {
            let mut q = shared.lock();
            loop {
                if let Some(job) = q.next.pop_front().or_else(|| q.jobs.pop_front()) {
                    q.running += 1;
                    break job;
                }
                if q.closed {
                    q.alive -= 1;
                    shared.exited.notify_all();
                    return;
                }
                q = shared.wake.wait(q).unwrap_or_else(|e| e.into_inner());
            }
        };
        let deliver = job();
        shared.lock().running -= 1;
        deliver();
    }
}

/// The pending result of an admitted job.
#[derive(Debug)]
pub struct JobHandle<T> {
    rx: oneshot::Receiver<Result<T, JobPanicked>>,
}

impl<T> Future for JobHandle<T> {
    type Output = Result<T, JobPanicked>;
    fn poll(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        // A dropped sender means the job never ran to completion: treat it as a panic.
        Pin::new(&mut self.rx)
            .poll(cx)
            .map(|r| r.unwrap_or(Err(JobPanicked)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    /// Occupy every worker and the queue with jobs that wait on a gate.
    fn block(pool: &WorkerPool, n: usize) -> (Vec<JobHandle<()>>, mpsc::Sender<()>) {
        let (gate_tx, gate_rx) = mpsc::channel::<()>();
        let gate = Arc::new(Mutex::new(gate_rx));
        let handles = (0..n)
            .map(|_| {
                let gate = Arc::clone(&gate);
                pool.submit(move || {
                    let _ = gate.lock().unwrap().recv();
                })
                .unwrap()
            })
            .collect();
        (handles, gate_tx)
    }

    /// [`block`] `n` jobs, one for each of the pool's `n` workers, once all of them run.
    async fn hold(pool: &WorkerPool, n: usize) -> (Vec<JobHandle<()>>, mpsc::Sender<()>) {
        let held = block(pool, n);
        while pool.running() < n {
            tokio::task::yield_now().await;
        }
        held
    }

    #[tokio::test]
    async fn full_queue_refuses_at_once_and_recovers() {
        let pool = WorkerPool::new(2, 1);
        let (handles, gate) = block(&pool, 3);
        assert_eq!(pool.submit(|| ()).unwrap_err(), SubmitError::Full);
        assert!(!pool.has_room());
        for _ in 0..3 {
            gate.send(()).unwrap();
        }
        for h in handles {
            h.await.unwrap();
        }
        assert_eq!(pool.submit(|| 7).unwrap().await, Ok(7));
    }

    /// A later job of admitted work is admitted with every worker busy and the queue full,
    /// and runs before the new jobs that waited longer, in the order such jobs came; a job in
    /// reserved capacity is admitted too, and waits in order with the new jobs.
    #[tokio::test]
    async fn later_and_reserved_jobs_pass_a_full_queue_and_later_ones_run_before_new_jobs() {
        let pool = WorkerPool::new(1, 1);
        let (held, gate) = hold(&pool, 1).await;
        let order = Arc::new(Mutex::new(Vec::new()));
        let job = |name: &'static str| {
            let order = Arc::clone(&order);
            move || order.lock().unwrap().push(name)
        };
        let new = pool.submit(job("new")).unwrap();
        assert_eq!(pool.submit(job("refused")).unwrap_err(), SubmitError::Full);
        let reserved = pool.submit_reserved(job("reserved")).unwrap();
        let next = [
            pool.submit_next(job("next 1")).unwrap(),
            pool.submit_next(job("next 2")).unwrap(),
        ];
        assert_eq!((pool.queued(), pool.idle(), pool.has_room()), (4, 0, false));
        assert_eq!(pool.most_admitted(), 5, "counted past the bound");
        gate.send(()).unwrap();
        for h in held.into_iter().chain([new, reserved]).chain(next) {
            h.await.unwrap();
        }
        assert_eq!(
            *order.lock().unwrap(),
            ["next 1", "next 2", "new", "reserved"]
        );
        pool.close();
        assert_eq!(pool.submit_next(|| ()).unwrap_err(), SubmitError::ShutDown);
        assert_eq!(
            pool.submit_reserved(|| ()).unwrap_err(),
            SubmitError::ShutDown
        );
    }

    #[tokio::test]
    async fn idle_counts_workers_without_a_job_and_the_most_admitted_stays() {
        let pool = WorkerPool::new(2, 2);
        assert_eq!((pool.idle(), pool.most_admitted()), (2, 0));
        let (one, first) = block(&pool, 1);
        assert_eq!(pool.idle(), 1, "a job queued or running takes a worker");
        let (more, rest) = block(&pool, 2);
        assert_eq!((pool.idle(), pool.most_admitted()), (0, 3));
        first.send(()).unwrap();
        rest.send(()).unwrap();
        rest.send(()).unwrap();
        for h in one.into_iter().chain(more) {
            h.await.unwrap();
        }
        assert_eq!((pool.idle(), pool.most_admitted()), (2, 3));
    }

    #[tokio::test]
    async fn panic_in_a_job_is_an_error_and_the_worker_survives() {
        let pool = WorkerPool::new(1, 0);
        let r = pool.submit(|| -> u32 { panic!("boom") }).unwrap().await;
        assert_eq!(r, Err(JobPanicked));
        assert_eq!(pool.submit(|| 3).unwrap().await, Ok(3));
    }

    #[tokio::test]
    async fn close_drains_admitted_jobs() {
        let pool = WorkerPool::new(1, 4);
        let hs: Vec<_> = (0..4)
            .map(|i| pool.submit(move || i * 2).unwrap())
            .collect();
        pool.close();
        assert_eq!(pool.submit(|| 0).unwrap_err(), SubmitError::ShutDown);
        let mut out = Vec::new();
        for h in hs {
            out.push(h.await.unwrap());
        }
        assert_eq!(out, vec![0, 2, 4, 6]);
        pool.join();
    }

    #[tokio::test]
    async fn join_within_gives_up_on_a_stuck_job_and_joins_idle_workers() {
        let pool = WorkerPool::new(1, 0);
        let (handles, gate) = hold(&pool, 1).await;
        assert!(!pool.join_within(Duration::ZERO), "a worker is held");
        gate.send(()).unwrap();
        for h in handles {
            h.await.unwrap();
        }
        assert!(pool.join_within(Duration::from_secs(60)));
    }
}
