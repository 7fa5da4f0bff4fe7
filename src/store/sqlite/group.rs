//! Group commit: the updates that the store handles of one SQLite file in this process are
//! given at the same time wait in one queue; one of their callers (the leader) applies all the
//! waiting ones in one transaction with one durable commit (SQLite writes one writer at a time,
//! and each commit of `synchronous=FULL` costs an fsync: one fsync for many updates instead of
//! one each), then answers each of them. No thread of its own (the store layer has none): the
//! leader is whichever waiting caller finds no batch running, and it hands the role on when its
//! batch is answered. A caller alone finds the queue empty and applies its update at once.

use crate::map::update::UpdateAck;
pub use crate::store::Request;
use crate::store::StoreError;
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock, Weak};

/// What a request is answered (`Applied` only once durably committed).
pub type Answer = Result<UpdateAck, StoreError>;

/// Updates per batch at most: bounds a batch's transaction (and a waiter's latency) when a
/// queue is long.
const MAX_BATCH: usize = 64;

/// Operations per batch at most (one update holds up to 1000): a batch of large updates stays
/// a transaction of a few thousand plane writes.
const MAX_BATCH_OPS: usize = 4000;

#[derive(Default)]
struct State {
    waiting: VecDeque<(u64, Request)>,
    answers: HashMap<u64, Answer>,
    /// A caller is applying a batch.
    leading: bool,
    next_ticket: u64,
}

impl State {
    /// The oldest waiting requests, up to the batch's bounds (always at least one).
    fn take_batch(&mut self) -> (Vec<u64>, Vec<Request>) {
        let (mut tickets, mut batch, mut ops) = (Vec::new(), Vec::new(), 0);
        while let Some((_, r)) = self.waiting.front() {
            let n = r.up.ops.len();
            if !batch.is_empty() && (batch.len() == MAX_BATCH || ops + n > MAX_BATCH_OPS) {
                break;
            }
            let (t, r) = self.waiting.pop_front().expect("front() was Some");
            ops += n;
            tickets.push(t);
            batch.push(r);
        }
        (tickets, batch)
    }
}

/// The queue of one database file's updates in this process.
#[derive(Default)]
pub struct WriteQueue {
    state: Mutex<State>,
    /// Signalled when a batch is answered (the waiters look for their answer, or lead).
    answered: Condvar,
}

/// The queues by canonical file path: the store handles of one file share one queue (each
/// sender may open its own handle, as the bench's and the tests' senders do).
fn queues() -> &'static Mutex<HashMap<PathBuf, Weak<WriteQueue>>> {
    static QUEUES: OnceLock<Mutex<HashMap<PathBuf, Weak<WriteQueue>>>> = OnceLock::new();
    QUEUES.get_or_init(Default::default)
}

impl WriteQueue {
    /// The queue of the database file at `path` (an existing file), made when no handle of it
    /// is open.
    pub fn of(path: &Path) -> Arc<WriteQueue> {
        let key = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let mut all = queues().lock().unwrap_or_else(|e| e.into_inner());
        all.retain(|_, q| q.strong_count() > 0);
        if let Some(q) = all.get(&key).and_then(Weak::upgrade) {
            return q;
        }
        let q = Arc::new(WriteQueue::default());
        all.insert(key, Arc::downgrade(&q));
        q
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // a panicking leader is answered for by `Leading`'s drop: the state stays whole
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queue `req` and return its answer: a batch that another caller leads answers it, or
    /// this caller leads the next batch, applying it with `run` (one answer per request, in
    /// order, given only after the batch's commit).
    pub fn submit(&self, req: Request, run: impl FnMut(&[Request]) -> Vec<Answer>) -> Answer {
        let mut a = self.submit_all(vec![req], run);
        a.pop().expect("one answer per request")
    }

    /// Queue `reqs` one after another (no other caller's in between) and return their answers
    /// in order, as [`WriteQueue::submit`] does for one.
    pub fn submit_all(
        &self,
        reqs: Vec<Request>,
        mut run: impl FnMut(&[Request]) -> Vec<Answer>,
    ) -> Vec<Answer> {
        let mut st = self.lock();
        let first = st.next_ticket;
        let mut out: Vec<Option<Answer>> = reqs.iter().map(|_| None).collect();
        for r in reqs {
            let t = st.next_ticket;
            st.next_ticket += 1;
            st.waiting.push_back((t, r));
        }
        let mut left = out.len();
        loop {
            for (k, slot) in out.iter_mut().enumerate().filter(|(_, a)| a.is_none()) {
                if let Some(a) = st.answers.remove(&(first + k as u64)) {
                    *slot = Some(a);
                    left -= 1;
                }
            }
            if left == 0 {
                return out
                    .into_iter()
                    .map(|a| a.expect("every ticket answered"))
                    .collect();
            }
            if st.leading {
                st = self.answered.wait(st).unwrap_or_else(|e| e.into_inner());
                continue;
            }
            st.leading = true;
            let (tickets, batch) = st.take_batch();
            drop(st);
            let mut lead = Leading {
                queue: self,
                tickets,
                answers: Vec::new(),
            };
            lead.answers = run(&batch);
            drop(lead);
            st = self.lock();
        }
    }
}

/// A batch being applied: dropped, it hands out its answers and the leader's role, also when
/// the leader panicked (those waiters are told [`StoreError::WriterLost`], none waits forever).
struct Leading<'q> {
    queue: &'q WriteQueue,
    tickets: Vec<u64>,
    answers: Vec<Answer>,
}

impl Drop for Leading<'_> {
    fn drop(&mut self) {
        let mut st = self.queue.lock();
        let mut answers = std::mem::take(&mut self.answers).into_iter();
        for t in self.tickets.drain(..) {
            let a = answers.next().unwrap_or(Err(StoreError::WriterLost));
            st.answers.insert(t, a);
        }
        st.leading = false;
        drop(st);
        self.queue.answered.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::update::{Limits, MapUpdate};

    fn req(id: &str, ops: usize) -> Request {
        Request {
            up: MapUpdate {
                id: id.into(),
                sender: String::new(),
                comment: String::new(),
                expected_tiles: Vec::new(),
                ops: (0..ops as u32)
                    .map(crate::map::update::MapOp::Retire)
                    .collect(),
            },
            time_ns: 0,
            limits: Limits::default(),
        }
    }

    #[test]
    fn a_batch_is_bounded_by_updates_and_operations_and_never_empty() {
        let mut st = State::default();
        (0..100).for_each(|k| st.waiting.push_back((k, req("u", 1))));
        assert_eq!(st.take_batch().1.len(), MAX_BATCH);
        let mut st = State::default();
        (0..10).for_each(|k| st.waiting.push_back((k, req("u", 1000))));
        assert_eq!(st.take_batch().1.len(), MAX_BATCH_OPS / 1000);
        let mut st = State::default();
        st.waiting.push_back((0, req("big", MAX_BATCH_OPS + 1)));
        assert_eq!(st.take_batch().0, vec![0]);
    }

    #[test]
    fn a_lone_caller_leads_its_own_batch_and_a_panicking_leader_answers_writer_lost() {
        let q = WriteQueue::default();
        let a = q.submit(req("alone", 1), |b| {
            assert_eq!(b.len(), 1);
            vec![Ok(UpdateAck::Rejected { reason: "x".into() })]
        });
        assert!(matches!(a, Ok(UpdateAck::Rejected { .. })));
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            q.submit(req("boom", 1), |_| panic!("leader fails"))
        }));
        assert!(r.is_err());
        let st = q.lock();
        assert!(!st.leading, "the role was handed on");
        assert!(matches!(
            st.answers.get(&1),
            Some(Err(StoreError::WriterLost))
        ));
    }
}
