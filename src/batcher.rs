//! Dynamic batching: concurrent requests become items queued for one shared model on a worker thread.
//!
//! An actor behind a bounded queue (text-embeddings-inference style): `submit` never blocks and never
//! grows memory past `max_queue` items (it answers [`SubmitError::QueueFull`] at once); the worker takes
//! up to `max_batch_size` items, waiting at most `max_wait` for a batch to fill once the first item is
//! there. Items whose deadline passed while queued, or whose caller went away (cancelled gRPC call:
//! the ticket was dropped), are answered or skipped before compute. A request's items are admitted
//! all-or-none, and its answer arrives once, when its last item is done.
//!
//! Other model work (a SKU's patch embedding) runs on the same thread between batches
//! ([`Batcher::run_between_batches`]), so it never computes beside a batch on the same cores; when
//! both wait, they take turns.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatcherConfig {
    pub max_batch_size: usize,
    pub max_wait: Duration,
    /// Items (not requests) that may wait at once.
    pub max_queue: usize,
}

impl BatcherConfig {
    /// `serve`'s `--max-batch-size`, `--max-wait-ms` and `--max-queue` take their defaults from these.
    pub const DEFAULT_MAX_BATCH_SIZE: usize = 8;
    pub const DEFAULT_MAX_WAIT_MS: u64 = 4;
    pub const DEFAULT_MAX_QUEUE: usize = 128;
}

impl Default for BatcherConfig {
    fn default() -> Self {
        Self {
            max_batch_size: Self::DEFAULT_MAX_BATCH_SIZE,
            max_wait: Duration::from_millis(Self::DEFAULT_MAX_WAIT_MS),
            max_queue: Self::DEFAULT_MAX_QUEUE,
        }
    }
}

/// What the worker thread runs: one call per batch, one result per item, in order.
pub trait BatchRunner: Send + 'static {
    type Item: Send + 'static;
    type Output: Send + 'static;
    fn run(&mut self, items: Vec<Self::Item>) -> Vec<anyhow::Result<Self::Output>>;
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    #[error("the inference queue is full ({depth} of {capacity} items waiting, {requested} more asked); retry with backoff")]
    QueueFull {
        depth: usize,
        capacity: usize,
        requested: usize,
    },
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("a request needs at least one item")]
    Empty,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ItemError {
    #[error("deadline exceeded after {queued_ms} ms in the queue, before inference")]
    DeadlineExceeded { queued_ms: u64 },
    #[error("inference failed: {0}")]
    Failed(String),
    #[error("the server is shutting down")]
    ShuttingDown,
}

#[derive(Debug)]
pub struct ItemResult<O> {
    pub output: Result<O, ItemError>,
    pub queue_time: Duration,
    pub compute_time: Duration,
    /// Size of the batch the item ran in (0 when it never ran).
    pub batch_size: usize,
}

/// The answer to one `submit`: every item's result, in submission order.
pub type Ticket<O> = oneshot::Receiver<Vec<ItemResult<O>>>;

/// One submitted request: results gathered here until its last item is done.
struct RequestSlot<O> {
    state: Mutex<SlotState<O>>,
}

struct SlotState<O> {
    results: Vec<Option<ItemResult<O>>>,
    remaining: usize,
    tx: Option<oneshot::Sender<Vec<ItemResult<O>>>>,
}

impl<O> RequestSlot<O> {
    fn is_cancelled(&self) -> bool {
        let st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        st.tx.as_ref().is_none_or(|tx| tx.is_closed())
    }

    fn complete(&self, index: usize, result: ItemResult<O>) {
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        if st.results[index].is_none() {
            st.results[index] = Some(result);
            st.remaining -= 1;
        }
        if st.remaining == 0 {
            if let Some(tx) = st.tx.take() {
                let results = st.results.iter_mut().filter_map(Option::take).collect();
                // The caller may have gone away meanwhile; nothing to do then.
                let _ = tx.send(results);
            }
        }
    }
}

struct Queued<I, O> {
    item: I,
    slot: Arc<RequestSlot<O>>,
    index: usize,
    enqueued: Instant,
    deadline: Option<Instant>,
}

/// Work for the worker thread besides batches.
type Job = Box<dyn FnOnce() + Send>;

struct Queue<I, O> {
    items: VecDeque<Queued<I, O>>,
    jobs: VecDeque<Job>,
    closed: bool,
}

struct Shared<I, O> {
    queue: Mutex<Queue<I, O>>,
    ready: Condvar,
    cfg: BatcherConfig,
    /// Items on their way (admitted, not yet submitted): the worker waits for a batch to fill only
    /// while there are some ([`Batcher::wait_only_for_arrivals`]).
    arrivals: std::sync::OnceLock<Box<dyn Fn() -> usize + Send + Sync>>,
    /// Items of the batch the worker is computing now.
    computing: std::sync::atomic::AtomicUsize,
}

pub struct Batcher<I, O> {
    shared: Arc<Shared<I, O>>,
    worker: Mutex<Option<JoinHandle<()>>>,
}

impl<I: Send + 'static, O: Send + 'static> Batcher<I, O> {
    pub fn new<R: BatchRunner<Item = I, Output = O>>(cfg: BatcherConfig, runner: R) -> Self {
        let cfg = BatcherConfig {
            max_batch_size: cfg.max_batch_size.max(1),
            max_queue: cfg.max_queue.max(1),
            ..cfg
        };
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue {
                items: VecDeque::new(),
                jobs: VecDeque::new(),
                closed: false,
            }),
            ready: Condvar::new(),
            cfg,
            arrivals: std::sync::OnceLock::new(),
            computing: std::sync::atomic::AtomicUsize::new(0),
        });
        let worker_shared = shared.clone();
        let worker = std::thread::Builder::new()
            .name("skupatch-model".into())
            .spawn(move || worker_loop(worker_shared, runner))
            .expect("spawning the model worker thread");
        Self {
            shared,
            worker: Mutex::new(Some(worker)),
        }
    }

    pub fn config(&self) -> BatcherConfig {
        self.shared.cfg
    }

    /// Items waiting now.
    pub fn queue_depth(&self) -> usize {
        self.lock().items.len()
    }

    /// Items of the batch being computed now (0 between batches).
    pub fn computing(&self) -> usize {
        self.shared
            .computing
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Queues all of `items` or none of them.
    /// From now on the worker waits for a batch to fill only while `on_the_way()` (items admitted
    /// upstream but not yet submitted) is positive: under load batches fill as before, an idle call
    /// starts at once. Without it the worker always waits up to `max_wait`.
    pub fn wait_only_for_arrivals(&self, on_the_way: impl Fn() -> usize + Send + Sync + 'static) {
        let _ = self.shared.arrivals.set(Box::new(on_the_way));
    }

    pub fn submit(
        &self,
        items: Vec<I>,
        deadline: Option<Instant>,
    ) -> Result<Ticket<O>, SubmitError> {
        self.submit_releasing(items, deadline, ())
    }

    /// [`Batcher::submit`] that drops `held` (e.g. the items' admission reservation) once they are in
    /// the queue, under its lock: the worker never sees them both queued and still on their way.
    pub fn submit_releasing<G>(
        &self,
        items: Vec<I>,
        deadline: Option<Instant>,
        held: G,
    ) -> Result<Ticket<O>, SubmitError> {
        if items.is_empty() {
            return Err(SubmitError::Empty);
        }
        let (tx, rx) = oneshot::channel();
        let n = items.len();
        let slot = Arc::new(RequestSlot {
            state: Mutex::new(SlotState {
                results: (0..n).map(|_| None).collect(),
                remaining: n,
                tx: Some(tx),
            }),
        });
        let now = Instant::now();
        {
            let mut q = self.lock();
            if q.closed {
                return Err(SubmitError::ShuttingDown);
            }
            let depth = q.items.len();
            if depth + n > self.shared.cfg.max_queue {
                return Err(SubmitError::QueueFull {
                    depth,
                    capacity: self.shared.cfg.max_queue,
                    requested: n,
                });
            }
            for (index, item) in items.into_iter().enumerate() {
                q.items.push_back(Queued {
                    item,
                    slot: slot.clone(),
                    index,
                    enqueued: now,
                    deadline,
                });
            }
            metrics::gauge!("skupatch_queue_depth").set(q.items.len() as f64);
            drop(held);
        }
        self.shared.ready.notify_one();
        Ok(rx)
    }

    /// Runs `f` on the worker thread, between batches: it waits for the batch being computed, and
    /// when batches and jobs both wait, they alternate. Skipped when the receiver is dropped first
    /// (the caller went away). Callers bound how many jobs wait; the queue itself does not.
    pub fn run_between_batches<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<oneshot::Receiver<T>, SubmitError> {
        let (tx, rx) = oneshot::channel();
        let job: Job = Box::new(move || {
            if !tx.is_closed() {
                // The caller may go away meanwhile; nothing to do then.
                let _ = tx.send(f());
            }
        });
        {
            let mut q = self.lock();
            if q.closed {
                return Err(SubmitError::ShuttingDown);
            }
            q.jobs.push_back(job);
        }
        self.shared.ready.notify_one();
        Ok(rx)
    }

    /// Stops accepting work, lets the worker finish what is queued, and waits for it.
    pub fn shutdown(&self) {
        self.lock().closed = true;
        self.shared.ready.notify_all();
        let handle = self.worker.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(h) = handle {
            let _ = h.join();
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Queue<I, O>> {
        self.shared.queue.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl<I, O> Drop for Batcher<I, O> {
    fn drop(&mut self) {
        self.shared
            .queue
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .closed = true;
        self.shared.ready.notify_all();
        if let Some(h) = self
            .worker
            .get_mut()
            .unwrap_or_else(|p| p.into_inner())
            .take()
        {
            let _ = h.join();
        }
    }
}

/// What the worker does next.
enum Work<I, O> {
    Batch(Vec<Queued<I, O>>),
    Job(Job),
}

/// Takes the next batch or job: blocks until there is one; a batch waits up to `max_wait` for more
/// items once its first is there (only while more are on their way, when the batcher knows). A job
/// waiting goes first when no item does or when a batch ran last. Returns None once closed and
/// drained.
fn next_work<I, O>(shared: &Shared<I, O>, batch_ran_last: bool) -> Option<Work<I, O>> {
    let cfg = shared.cfg;
    let mut q = shared.queue.lock().unwrap_or_else(|p| p.into_inner());
    while q.items.is_empty() && q.jobs.is_empty() {
        if q.closed {
            return None;
        }
        q = shared.ready.wait(q).unwrap_or_else(|p| p.into_inner());
    }
    if q.items.is_empty() || batch_ran_last {
        if let Some(job) = q.jobs.pop_front() {
            return Some(Work::Job(job));
        }
    }
    let fill_by = Instant::now() + cfg.max_wait;
    let arrivals = shared.arrivals.get();
    while q.items.len() < cfg.max_batch_size && !q.closed {
        if arrivals.is_some_and(|on_the_way| on_the_way() == 0) {
            break;
        }
        let now = Instant::now();
        if now >= fill_by {
            break;
        }
        q = shared
            .ready
            .wait_timeout(q, fill_by - now)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
    let take = q.items.len().min(cfg.max_batch_size);
    let batch: Vec<_> = q.items.drain(..take).collect();
    metrics::gauge!("skupatch_queue_depth").set(q.items.len() as f64);
    Some(Work::Batch(batch))
}

fn worker_loop<R: BatchRunner>(shared: Arc<Shared<R::Item, R::Output>>, mut runner: R) {
    let mut batch_ran_last = false;
    while let Some(work) = next_work(&shared, batch_ran_last) {
        let batch = match work {
            Work::Batch(batch) => batch,
            Work::Job(job) => {
                batch_ran_last = false;
                let started = Instant::now();
                // A panicking job drops its sender: its caller gets an error, the worker goes on.
                let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(job));
                metrics::histogram!("skupatch_worker_job_seconds")
                    .record(started.elapsed().as_secs_f64());
                continue;
            }
        };
        batch_ran_last = true;
        let started = Instant::now();
        let mut live = Vec::with_capacity(batch.len());
        for q in batch {
            if q.slot.is_cancelled() {
                // Nobody waits for it: skip the compute. Still complete it so the slot is freed.
                metrics::counter!("skupatch_items_cancelled_total").increment(1);
                continue;
            }
            if q.deadline.is_some_and(|d| d <= started) {
                metrics::counter!("skupatch_items_deadline_exceeded_total").increment(1);
                let queued = started - q.enqueued;
                q.slot.complete(
                    q.index,
                    ItemResult {
                        output: Err(ItemError::DeadlineExceeded {
                            queued_ms: queued.as_millis() as u64,
                        }),
                        queue_time: queued,
                        compute_time: Duration::ZERO,
                        batch_size: 0,
                    },
                );
                continue;
            }
            live.push(q);
        }
        if live.is_empty() {
            continue;
        }
        let n = live.len();
        let mut metas = Vec::with_capacity(n);
        let mut items = Vec::with_capacity(n);
        for q in live {
            metas.push((q.slot, q.index, started - q.enqueued));
            items.push(q.item);
        }
        metrics::histogram!("skupatch_batch_size").record(n as f64);
        let computing = &shared.computing;
        computing.store(n, std::sync::atomic::Ordering::Relaxed);
        let outputs = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| runner.run(items)));
        computing.store(0, std::sync::atomic::Ordering::Relaxed);
        let compute_time = started.elapsed();
        metrics::histogram!("skupatch_inference_seconds").record(compute_time.as_secs_f64());
        let mut outputs: Vec<Option<anyhow::Result<R::Output>>> = match outputs {
            Ok(v) if v.len() == n => v.into_iter().map(Some).collect(),
            Ok(v) => {
                let msg = format!("the model returned {} results for {n} items", v.len());
                (0..n)
                    .map(|_| Some(Err(anyhow::anyhow!(msg.clone()))))
                    .collect()
            }
            Err(_) => (0..n)
                .map(|_| Some(Err(anyhow::anyhow!("the model panicked on this batch"))))
                .collect(),
        };
        for ((slot, index, queue_time), out) in metas.into_iter().zip(outputs.iter_mut()) {
            metrics::histogram!("skupatch_queue_seconds").record(queue_time.as_secs_f64());
            let output = match out.take().expect("one output per item") {
                Ok(o) => Ok(o),
                Err(e) => Err(ItemError::Failed(format!("{e:#}"))),
            };
            slot.complete(
                index,
                ItemResult {
                    output,
                    queue_time,
                    compute_time,
                    batch_size: n,
                },
            );
        }
    }
    // Closed: answer whatever is left (nothing, when shutdown drained the queue).
    let rest: Vec<_> = shared
        .queue
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .items
        .drain(..)
        .collect();
    for q in rest {
        q.slot.complete(
            q.index,
            ItemResult {
                output: Err(ItemError::ShuttingDown),
                queue_time: q.enqueued.elapsed(),
                compute_time: Duration::ZERO,
                batch_size: 0,
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Doubles its input and records the batch sizes it saw.
    struct Doubler {
        batches: Arc<Mutex<Vec<usize>>>,
        delay: Duration,
        calls: Arc<AtomicUsize>,
    }

    impl BatchRunner for Doubler {
        type Item = i64;
        type Output = i64;
        fn run(&mut self, items: Vec<i64>) -> Vec<anyhow::Result<i64>> {
            self.calls.fetch_add(1, Ordering::SeqCst);
            self.batches.lock().unwrap().push(items.len());
            std::thread::sleep(self.delay);
            items
                .into_iter()
                .map(|x| {
                    if x < 0 {
                        Err(anyhow::anyhow!("negative {x}"))
                    } else {
                        Ok(2 * x)
                    }
                })
                .collect()
        }
    }

    fn doubler(delay_ms: u64) -> (Doubler, Arc<Mutex<Vec<usize>>>, Arc<AtomicUsize>) {
        let batches = Arc::new(Mutex::new(Vec::new()));
        let calls = Arc::new(AtomicUsize::new(0));
        (
            Doubler {
                batches: batches.clone(),
                delay: Duration::from_millis(delay_ms),
                calls: calls.clone(),
            },
            batches,
            calls,
        )
    }

    #[tokio::test]
    async fn the_batch_being_computed_is_counted_until_it_finishes() {
        let (r, batches, _) = doubler(400);
        let cfg = BatcherConfig {
            max_batch_size: 4,
            max_wait: Duration::ZERO,
            max_queue: 16,
        };
        let b = Batcher::new(cfg, r);
        assert_eq!(b.computing(), 0);
        let ticket = b.submit(vec![1, 2, 3], None).unwrap();
        let t = Instant::now();
        while b.computing() == 0 && t.elapsed() < Duration::from_secs(20) {
            std::thread::sleep(Duration::from_millis(2));
        }
        // Taken off the queue, still counted: admission sees it as work ahead of a new call.
        assert_eq!((b.queue_depth(), b.computing()), (0, 3));
        let out = tokio::time::timeout(Duration::from_secs(20), ticket)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(out.len(), 3);
        assert_eq!(b.computing(), 0);
        assert_eq!(*batches.lock().unwrap(), vec![3]);
    }

    #[tokio::test]
    async fn the_worker_waits_for_a_batch_only_while_items_are_on_their_way() {
        let (r, batches, _) = doubler(0);
        let cfg = BatcherConfig {
            max_batch_size: 8,
            // Far longer than the test allows: a worker that waited for it would fail the test.
            max_wait: Duration::from_secs(120),
            max_queue: 64,
        };
        let b = Arc::new(Batcher::new(cfg, r));
        let on_the_way = Arc::new(AtomicUsize::new(0));
        let seen = on_the_way.clone();
        b.wait_only_for_arrivals(move || seen.load(Ordering::SeqCst));
        // Nothing else on its way: the lone item runs at once.
        let alone = b.submit(vec![1], None).unwrap();
        let got = tokio::time::timeout(Duration::from_secs(20), alone)
            .await
            .expect("an idle worker does not wait for a batch to fill")
            .unwrap();
        assert_eq!(*got[0].output.as_ref().unwrap(), 2);
        // Two more announced: the worker holds the first until the second arrives, then runs both
        // as one batch; the announcement ends as the items enter the queue.
        on_the_way.store(2, Ordering::SeqCst);
        struct Arrived(Arc<AtomicUsize>);
        impl Drop for Arrived {
            fn drop(&mut self) {
                self.0.fetch_sub(1, Ordering::SeqCst);
            }
        }
        let first = b
            .submit_releasing(vec![10], None, Arrived(on_the_way.clone()))
            .unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let second = b
            .submit_releasing(vec![20], None, Arrived(on_the_way.clone()))
            .unwrap();
        let (a, c) = tokio::time::timeout(Duration::from_secs(20), async {
            (first.await.unwrap(), second.await.unwrap())
        })
        .await
        .expect("the batch runs once nothing more is on its way");
        assert_eq!(
            (
                *a[0].output.as_ref().unwrap(),
                *c[0].output.as_ref().unwrap()
            ),
            (20, 40)
        );
        assert_eq!(*batches.lock().unwrap(), vec![1, 2]);
    }

    #[tokio::test]
    async fn results_come_back_in_order_and_batched() {
        let (r, batches, _) = doubler(20);
        let cfg = BatcherConfig {
            max_batch_size: 8,
            max_wait: Duration::from_millis(50),
            max_queue: 64,
        };
        let b = Arc::new(Batcher::new(cfg, r));
        let mut tickets = Vec::new();
        for i in 0..4 {
            tickets.push(b.submit(vec![i * 10, i * 10 + 1], None).unwrap());
        }
        for (i, t) in tickets.into_iter().enumerate() {
            let res = t.await.unwrap();
            let got: Vec<i64> = res.iter().map(|r| *r.output.as_ref().unwrap()).collect();
            let i = i as i64;
            assert_eq!(got, vec![20 * i, 20 * i + 2]);
        }
        let batches = batches.lock().unwrap().clone();
        assert_eq!(batches.iter().sum::<usize>(), 8);
        assert!(
            batches.iter().any(|&n| n > 1),
            "no batch formed: {batches:?}"
        );
        assert!(batches.iter().all(|&n| n <= 8));
    }

    #[tokio::test]
    async fn full_queue_rejects_at_once_and_admits_all_or_none() {
        let (r, _, _) = doubler(200);
        let cfg = BatcherConfig {
            max_batch_size: 1,
            max_wait: Duration::ZERO,
            max_queue: 3,
        };
        let b = Batcher::new(cfg, r);
        let first = b.submit(vec![1], None).unwrap();
        // Let the worker take the first item so the queue state is predictable.
        std::thread::sleep(Duration::from_millis(50));
        let second = b.submit(vec![2, 3], None).unwrap();
        let err = b.submit(vec![4, 5], None).unwrap_err();
        assert!(
            matches!(
                err,
                SubmitError::QueueFull {
                    depth: 2,
                    capacity: 3,
                    requested: 2
                }
            ),
            "{err:?}"
        );
        assert_eq!(
            b.queue_depth(),
            2,
            "a rejected request must not leave items behind"
        );
        assert_eq!(first.await.unwrap()[0].output, Ok(2));
        assert_eq!(second.await.unwrap().len(), 2);
    }

    #[tokio::test]
    async fn expired_items_are_dropped_before_compute() {
        let (r, _, calls) = doubler(150);
        let cfg = BatcherConfig {
            max_batch_size: 1,
            max_wait: Duration::ZERO,
            max_queue: 8,
        };
        let b = Batcher::new(cfg, r);
        let busy = b.submit(vec![1], None).unwrap();
        let late = b
            .submit(vec![2], Some(Instant::now() + Duration::from_millis(20)))
            .unwrap();
        let res = late.await.unwrap();
        assert!(
            matches!(res[0].output, Err(ItemError::DeadlineExceeded { .. })),
            "{:?}",
            res[0].output
        );
        busy.await.unwrap();
        assert_eq!(
            calls.load(Ordering::SeqCst),
            1,
            "the expired item must not reach the model"
        );
    }

    #[tokio::test]
    async fn cancelled_items_are_skipped() {
        let (r, _, calls) = doubler(150);
        let cfg = BatcherConfig {
            max_batch_size: 1,
            max_wait: Duration::ZERO,
            max_queue: 8,
        };
        let b = Batcher::new(cfg, r);
        let busy = b.submit(vec![1], None).unwrap();
        drop(b.submit(vec![2, 3], None).unwrap());
        let after = b.submit(vec![4], None).unwrap();
        assert_eq!(busy.await.unwrap()[0].output, Ok(2));
        assert_eq!(after.await.unwrap()[0].output, Ok(8));
        assert_eq!(
            calls.load(Ordering::SeqCst),
            2,
            "cancelled items must not reach the model"
        );
    }

    #[tokio::test]
    async fn item_errors_stay_per_item() {
        let (r, _, _) = doubler(0);
        let b = Batcher::new(BatcherConfig::default(), r);
        let res = b.submit(vec![3, -1], None).unwrap().await.unwrap();
        assert_eq!(res[0].output, Ok(6));
        assert!(matches!(&res[1].output, Err(ItemError::Failed(m)) if m.contains("negative")));
    }

    #[tokio::test]
    async fn shutdown_finishes_queued_work_then_refuses() {
        let (r, _, _) = doubler(30);
        let cfg = BatcherConfig {
            max_batch_size: 2,
            max_wait: Duration::ZERO,
            max_queue: 16,
        };
        let b = Batcher::new(cfg, r);
        let tickets: Vec<_> = (0..5).map(|i| b.submit(vec![i], None).unwrap()).collect();
        b.shutdown();
        for (i, t) in tickets.into_iter().enumerate() {
            assert_eq!(t.await.unwrap()[0].output, Ok(2 * i as i64));
        }
        assert_eq!(
            b.submit(vec![1], None).unwrap_err(),
            SubmitError::ShuttingDown
        );
    }

    /// Logs batches and jobs in the order the worker runs them.
    struct Recorder {
        log: Arc<Mutex<Vec<String>>>,
        delay: Duration,
    }

    impl BatchRunner for Recorder {
        type Item = i64;
        type Output = i64;
        fn run(&mut self, items: Vec<i64>) -> Vec<anyhow::Result<i64>> {
            self.log.lock().unwrap().push(format!("batch {items:?}"));
            std::thread::sleep(self.delay);
            items.into_iter().map(Ok).collect()
        }
    }

    fn job(log: &Arc<Mutex<Vec<String>>>, name: &'static str) -> impl FnOnce() -> String {
        let log = log.clone();
        move || {
            log.lock().unwrap().push(format!("job {name}"));
            std::thread::current()
                .name()
                .unwrap_or_default()
                .to_string()
        }
    }

    #[tokio::test]
    async fn jobs_run_on_the_worker_between_batches_taking_turns() {
        let log = Arc::new(Mutex::new(Vec::new()));
        let cfg = BatcherConfig {
            max_batch_size: 1,
            max_wait: Duration::ZERO,
            max_queue: 8,
        };
        let r = Recorder {
            log: log.clone(),
            delay: Duration::from_millis(60),
        };
        let b = Batcher::new(cfg, r);
        let first = b.submit(vec![1], None).unwrap();
        // Let the worker take the first item, so everything below waits behind it.
        std::thread::sleep(Duration::from_millis(20));
        let second = b.submit(vec![2], None).unwrap();
        let third = b.submit(vec![3], None).unwrap();
        let a = b.run_between_batches(job(&log, "a")).unwrap();
        let c = b.run_between_batches(job(&log, "b")).unwrap();
        assert_eq!(a.await.unwrap(), "skupatch-model");
        assert_eq!(c.await.unwrap(), "skupatch-model");
        for t in [first, second, third] {
            assert!(t.await.unwrap()[0].output.is_ok());
        }
        assert_eq!(
            *log.lock().unwrap(),
            ["batch [1]", "job a", "batch [2]", "job b", "batch [3]"]
        );
    }

    #[tokio::test]
    async fn abandoned_and_panicking_jobs_leave_the_worker_serving() {
        let (r, _, _) = doubler(60);
        let b = Batcher::new(BatcherConfig::default(), r);
        let busy = b.submit(vec![1], None).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let ran = Arc::new(AtomicUsize::new(0));
        let counter = ran.clone();
        // Dropped while the batch runs: never started.
        drop(
            b.run_between_batches(move || counter.fetch_add(1, Ordering::SeqCst))
                .unwrap(),
        );
        let panicked = b
            .run_between_batches(|| -> i64 { panic!("a job failed") })
            .unwrap();
        assert!(panicked.await.is_err(), "a panicked job has no answer");
        assert_eq!(busy.await.unwrap()[0].output, Ok(2));
        assert_eq!(
            b.submit(vec![4], None).unwrap().await.unwrap()[0].output,
            Ok(8)
        );
        assert_eq!(b.run_between_batches(|| 7).unwrap().await.unwrap(), 7);
        assert_eq!(ran.load(Ordering::SeqCst), 0, "the abandoned job ran");
        b.shutdown();
        assert_eq!(
            b.run_between_batches(|| 0).unwrap_err(),
            SubmitError::ShuttingDown
        );
    }
}
