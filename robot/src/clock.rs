//! Time for the control loop: a monotonic clock for real arms, a manual one for deterministic
//! tests and simulation. Every timestamp in the crate is a [`Duration`] since the clock's epoch.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A monotonic time source.
pub trait Clock: Send + Sync {
    /// Time since the clock's epoch.
    fn now(&self) -> Duration;
}

/// Wall-clock monotonic time ([`Instant`]) since the clock was made.
#[derive(Debug, Clone)]
pub struct MonotonicClock {
    epoch: Instant,
}

impl MonotonicClock {
    /// A clock whose epoch is now.
    pub fn new() -> Self {
        MonotonicClock {
            epoch: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Duration {
        self.epoch.elapsed()
    }
}

/// A clock that moves only when told to; clones share the same time.
#[derive(Debug, Clone, Default)]
pub struct ManualClock {
    nanos: Arc<AtomicU64>,
}

impl ManualClock {
    /// A clock at time zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// Move time forward by `dt`.
    pub fn advance(&self, dt: Duration) {
        self.nanos.fetch_add(dt.as_nanos() as u64, Ordering::SeqCst);
    }

    /// Set the time (it may not go backwards; an earlier time is ignored).
    pub fn set(&self, t: Duration) {
        self.nanos.fetch_max(t.as_nanos() as u64, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.nanos.load(Ordering::SeqCst))
    }
}

/// Paces a loop at a fixed period on the wall clock with absolute deadlines, so that the rate
/// does not drift with the loop body's run time (a late cycle is followed by a shorter wait,
/// and cycles missed entirely are counted, not run in a burst).
#[derive(Debug)]
pub struct Ticker {
    period: Duration,
    epoch: Instant,
    next: u64,
    missed: u64,
}

impl Ticker {
    /// A ticker whose first tick is one period from now.
    pub fn new(period: Duration) -> Self {
        Ticker {
            period: period.max(Duration::from_micros(1)),
            epoch: Instant::now(),
            next: 1,
            missed: 0,
        }
    }

    /// Sleep until the next tick. Returns how many ticks were missed since the last call.
    pub fn wait(&mut self) -> u64 {
        let deadline = self.epoch + self.period * self.next as u32;
        let now = Instant::now();
        let mut missed = 0;
        if now < deadline {
            std::thread::sleep(deadline - now);
            self.next += 1;
        } else {
            let behind = (now - self.epoch).as_nanos() / self.period.as_nanos();
            missed = (behind as u64).saturating_sub(self.next);
            self.next = behind as u64 + 1;
        }
        self.missed += missed;
        missed
    }

    /// Ticks missed in total.
    pub fn missed(&self) -> u64 {
        self.missed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticker_keeps_absolute_deadlines() {
        let start = Instant::now();
        let mut t = Ticker::new(Duration::from_millis(2));
        for _ in 0..10 {
            t.wait();
        }
        // Ten 2 ms ticks end no earlier than 20 ms after the start (sleep never returns early).
        assert!(start.elapsed() >= Duration::from_millis(20));
    }

    #[test]
    fn manual_clock_never_goes_back() {
        let c = ManualClock::new();
        c.advance(Duration::from_millis(5));
        c.set(Duration::from_millis(1));
        assert_eq!(c.now(), Duration::from_millis(5));
    }
}
