//! The recorder thread: the control thread hands records over a bounded channel and never
//! waits on disk. Its full-queue rule is chosen per clock: on real time a record that does not
//! fit is dropped and counted (the count is written into the episode's end record and marks
//! the recording incomplete); on simulated time the control thread waits, because simulated
//! time does not move while it does, so simulated recordings are always complete.

use crate::record::{Record, RecordError, RecordSink};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

enum Msg {
    Record(Record),
    Flush(mpsc::Sender<()>),
}

/// The recorder thread and its queue.
pub struct Recorder {
    tx: Option<SyncSender<Msg>>,
    blocking: bool,
    dropped: Arc<AtomicU64>,
    failed: Arc<AtomicBool>,
    error: Arc<Mutex<Option<RecordError>>>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("blocking", &self.blocking)
            .field("dropped", &self.dropped.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl Recorder {
    /// Starts the thread over `sink` with a queue of `capacity` records; `blocking` chooses
    /// the full-queue rule (see the module docs).
    pub fn spawn(mut sink: Box<dyn RecordSink>, capacity: usize, blocking: bool) -> Recorder {
        let (tx, rx): (SyncSender<Msg>, Receiver<Msg>) = mpsc::sync_channel(capacity.max(1));
        let failed = Arc::new(AtomicBool::new(false));
        let error = Arc::new(Mutex::new(None));
        let (f2, e2) = (failed.clone(), error.clone());
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || {
                let fail = |e: RecordError| {
                    f2.store(true, Ordering::SeqCst);
                    e2.lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .get_or_insert(e);
                };
                while let Ok(msg) = rx.recv() {
                    match msg {
                        Msg::Record(r) => {
                            if !f2.load(Ordering::SeqCst) {
                                if let Err(e) = sink.write(&r) {
                                    fail(e);
                                }
                            }
                        }
                        Msg::Flush(ack) => {
                            let _ = ack.send(());
                        }
                    }
                }
                if let Err(e) = sink.close() {
                    fail(e);
                }
            })
            .expect("spawning the recorder thread");
        Recorder {
            tx: Some(tx),
            blocking,
            dropped: Arc::new(AtomicU64::new(0)),
            failed,
            error,
            thread: Some(thread),
        }
    }

    /// Hands a record over (see the module docs for a full queue).
    pub fn send(&self, record: Record) {
        let Some(tx) = &self.tx else { return };
        if self.blocking {
            if tx.send(Msg::Record(record)).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        } else if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) =
            tx.try_send(Msg::Record(record))
        {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Records dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Whether the sink has failed (nothing more is written).
    pub fn failed(&self) -> bool {
        self.failed.load(Ordering::SeqCst)
    }

    /// Waits until everything sent so far has been written (between episodes).
    pub fn flush(&self) -> Result<(), RecordError> {
        if let Some(tx) = &self.tx {
            let (ack, done) = mpsc::channel();
            if tx.send(Msg::Flush(ack)).is_ok() {
                let _ = done.recv();
            }
        }
        self.take_error()
    }

    /// The sink's first error, if any (taken once).
    pub fn take_error(&self) -> Result<(), RecordError> {
        match self.error.lock().unwrap_or_else(|p| p.into_inner()).take() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Closes the sink and waits for the thread.
    pub fn finish(mut self) -> Result<(), RecordError> {
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.take_error()
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{FaultRecord, MemorySink};
    use std::time::Duration;

    fn fault(i: u64) -> Record {
        Record::Fault(FaultRecord {
            time: Duration::from_millis(i),
            step: i,
            source: "test".into(),
            kind: "t".into(),
            message: String::new(),
        })
    }

    /// A sink that blocks until released, to fill the queue.
    struct Gate(Arc<Mutex<()>>, MemorySink);
    impl RecordSink for Gate {
        fn write(&mut self, r: &Record) -> Result<(), RecordError> {
            let _g = self.0.lock().unwrap();
            self.1.write(r)
        }
        fn close(&mut self) -> Result<(), RecordError> {
            Ok(())
        }
    }

    #[test]
    fn blocking_recorder_keeps_everything_in_order() {
        let sink = MemorySink::default();
        let rec = Recorder::spawn(Box::new(sink.clone()), 2, true);
        for i in 0..100 {
            rec.send(fault(i));
        }
        rec.flush().unwrap();
        let got = sink.records.lock().unwrap();
        assert_eq!(got.len(), 100);
        assert!(got
            .iter()
            .enumerate()
            .all(|(i, r)| matches!(r, Record::Fault(f) if f.step == i as u64)));
        assert_eq!(rec.dropped(), 0);
    }

    #[test]
    fn real_time_recorder_drops_and_counts_instead_of_waiting() {
        let gate = Arc::new(Mutex::new(()));
        let sink = MemorySink::default();
        let held = gate.lock().unwrap();
        let rec = Recorder::spawn(Box::new(Gate(gate.clone(), sink.clone())), 4, false);
        for i in 0..50 {
            rec.send(fault(i));
        }
        drop(held);
        rec.flush().unwrap();
        let kept = sink.records.lock().unwrap().len() as u64;
        // The writer holds one record, the queue four; the rest were dropped and counted.
        assert!(kept <= 5 + 1, "{kept}");
        assert_eq!(kept + rec.dropped(), 50);
    }

    struct Failing;
    impl RecordSink for Failing {
        fn write(&mut self, _r: &Record) -> Result<(), RecordError> {
            Err(RecordError::Other {
                path: "x.mcap".into(),
                reason: "disk full".into(),
            })
        }
        fn close(&mut self) -> Result<(), RecordError> {
            Ok(())
        }
    }

    #[test]
    fn a_failing_sink_is_reported() {
        let rec = Recorder::spawn(Box::new(Failing), 4, true);
        rec.send(fault(0));
        let e = rec.flush().unwrap_err();
        assert!(e.to_string().contains("disk full"));
        assert!(rec.failed());
    }
}
