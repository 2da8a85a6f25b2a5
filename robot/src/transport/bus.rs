//! An in-process CAN bus: every frame a port sends is delivered, timestamped on the bus's
//! clock, to every other port. The simulator's arms and the rig's drivers talk over it exactly
//! as over SocketCAN.
//!
//! ```
//! use robot::clock::ManualClock;
//! use robot::transport::{bus::VirtualBus, CanTransport};
//! use robot::CanFrame;
//! use std::sync::Arc;
//! let bus = VirtualBus::new(Arc::new(ManualClock::new()));
//! let mut host = bus.port("host");
//! let mut arm = bus.port("arm");
//! host.send(&CanFrame::new(0x471, &[7, 2, 0, 0, 0, 0, 0, 0]).unwrap()).unwrap();
//! assert_eq!(arm.try_recv().unwrap().unwrap().frame.id(), 0x471);
//! assert!(host.try_recv().unwrap().is_none()); // no echo of one's own frames
//! ```

use super::{CanTransport, TransportError};
use crate::clock::Clock;
use crate::frame::{CanFrame, TimedFrame};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::Duration;

/// Frames a port may hold unread before the oldest are dropped (a real socket's receive buffer
/// is finite too); about 3 s of one arm's feedback.
pub const PORT_QUEUE_LIMIT: usize = 10_000;

struct PortInner {
    name: String,
    queue: Mutex<VecDeque<TimedFrame>>,
    ready: Condvar,
    connected: AtomicBool,
    dropped: AtomicU64,
}

struct BusInner {
    clock: Arc<dyn Clock>,
    ports: Mutex<Vec<Weak<PortInner>>>,
    frames: AtomicU64,
}

/// The bus. Cheap to clone; clones are the same bus.
#[derive(Clone)]
pub struct VirtualBus {
    inner: Arc<BusInner>,
}

impl VirtualBus {
    /// A bus whose receive timestamps come from `clock`.
    pub fn new(clock: Arc<dyn Clock>) -> Self {
        VirtualBus {
            inner: Arc::new(BusInner {
                clock,
                ports: Mutex::new(Vec::new()),
                frames: AtomicU64::new(0),
            }),
        }
    }

    /// Attach a new port (a node on the bus).
    pub fn port(&self, name: &str) -> BusPort {
        let inner = Arc::new(PortInner {
            name: name.to_string(),
            queue: Mutex::new(VecDeque::new()),
            ready: Condvar::new(),
            connected: AtomicBool::new(true),
            dropped: AtomicU64::new(0),
        });
        lock(&self.inner.ports).push(Arc::downgrade(&inner));
        BusPort {
            bus: self.inner.clone(),
            inner,
        }
    }

    /// How many frames have been put on the bus.
    pub fn frames_sent(&self) -> u64 {
        self.inner.frames.load(Ordering::Relaxed)
    }

    /// The bus's clock.
    pub fn clock(&self) -> Arc<dyn Clock> {
        self.inner.clock.clone()
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding the lock leaves plain data behind; keep using it.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// One node's connection to a [`VirtualBus`].
pub struct BusPort {
    bus: Arc<BusInner>,
    inner: Arc<PortInner>,
}

impl BusPort {
    /// Plug the node in or pull its cable: a disconnected port neither sends nor receives
    /// (frames it sends are lost, as on an unplugged bus).
    pub fn set_connected(&self, connected: bool) {
        self.inner.connected.store(connected, Ordering::SeqCst);
    }

    /// A handle that can plug and unplug this port from elsewhere (fault injection in tests).
    pub fn link(&self) -> PortLink {
        PortLink {
            inner: self.inner.clone(),
        }
    }

    /// Frames dropped because this port's queue was full.
    pub fn dropped(&self) -> u64 {
        self.inner.dropped.load(Ordering::Relaxed)
    }
}

/// Plugs a [`BusPort`] in or out from another owner.
#[derive(Clone)]
pub struct PortLink {
    inner: Arc<PortInner>,
}

impl PortLink {
    /// See [`BusPort::set_connected`].
    pub fn set_connected(&self, connected: bool) {
        self.inner.connected.store(connected, Ordering::SeqCst);
    }
}

impl CanTransport for BusPort {
    fn name(&self) -> &str {
        &self.inner.name
    }

    fn send(&mut self, frame: &CanFrame) -> Result<(), TransportError> {
        if !self.inner.connected.load(Ordering::SeqCst) {
            return Ok(());
        }
        let timed = TimedFrame {
            time: self.bus.clock.now(),
            frame: *frame,
        };
        self.bus.frames.fetch_add(1, Ordering::Relaxed);
        let mut ports = lock(&self.bus.ports);
        ports.retain(|w| w.strong_count() > 0);
        for p in ports.iter().filter_map(Weak::upgrade) {
            if Arc::ptr_eq(&p, &self.inner) || !p.connected.load(Ordering::SeqCst) {
                continue;
            }
            let mut q = lock(&p.queue);
            if q.len() >= PORT_QUEUE_LIMIT {
                q.pop_front();
                p.dropped.fetch_add(1, Ordering::Relaxed);
            }
            q.push_back(timed);
            p.ready.notify_one();
        }
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<TimedFrame>, TransportError> {
        Ok(lock(&self.inner.queue).pop_front())
    }

    fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<TimedFrame>, TransportError> {
        let q = lock(&self.inner.queue);
        let (mut q, _) = self
            .inner
            .ready
            .wait_timeout_while(q, timeout, |q| q.is_empty())
            .unwrap_or_else(|p| p.into_inner());
        Ok(q.pop_front())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;

    #[test]
    fn delivers_to_others_with_the_bus_time_and_honours_unplugging() {
        let clock = ManualClock::new();
        let bus = VirtualBus::new(Arc::new(clock.clone()));
        let mut a = bus.port("a");
        let mut b = bus.port("b");
        let mut c = bus.port("c");
        clock.advance(Duration::from_millis(7));
        a.send(&CanFrame::new(0x2A1, &[0; 8]).unwrap()).unwrap();
        let got = b.try_recv().unwrap().unwrap();
        assert_eq!(got.time, Duration::from_millis(7));
        assert!(c.try_recv().unwrap().is_some());
        assert!(a.try_recv().unwrap().is_none());
        c.set_connected(false);
        a.send(&CanFrame::new(0x2A2, &[0; 8]).unwrap()).unwrap();
        c.send(&CanFrame::new(0x2A3, &[0; 8]).unwrap()).unwrap();
        assert!(c.try_recv().unwrap().is_none());
        assert_eq!(b.try_recv().unwrap().unwrap().frame.id(), 0x2A2);
        assert!(b.try_recv().unwrap().is_none());
        assert_eq!(bus.frames_sent(), 2);
    }

    #[test]
    fn recv_timeout_wakes_on_a_frame_from_another_thread() {
        let bus = VirtualBus::new(Arc::new(crate::clock::MonotonicClock::new()));
        let mut a = bus.port("a");
        let mut b = bus.port("b");
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            a.send(&CanFrame::new(0x100, &[1]).unwrap()).unwrap();
        });
        let got = b.recv_timeout(Duration::from_secs(5)).unwrap();
        assert_eq!(got.unwrap().frame.data(), &[1]);
        t.join().unwrap();
    }
}
