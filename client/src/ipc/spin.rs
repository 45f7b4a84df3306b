//! Bounded busy-polling before a blocking wait, for every party on the job path (dispatcher,
//! sampler threads, workers).
//!
//! Why: a plan step crosses six hand-offs between threads and processes (sampler thread →
//! dispatcher → denoiser → dispatcher → evaluator → dispatcher → sampler thread). On the VMs this
//! runs on, waking a process whose CPU went idle costs ~80 µs (the idle vCPU halts and the wake-up
//! interrupt goes through the hypervisor) against ~7 µs while the CPU still runs: the IPC sweep of
//! `jm2d-service bench` on an otherwise idle machine gave 76–106 µs per job round trip with
//! blocking waits only. A party that expects work soon therefore polls for up to a window,
//! yielding the CPU between polls (so a poller costs little when another thread needs the core),
//! and only then blocks. In-process rayon workers spin before sleeping for the same reason.
//! A window of 0 turns polling off (blocking waits only), e.g. on a machine shared with other
//! latency-insensitive work.

use std::time::{Duration, Instant};

/// How long a waiting party polls before it blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpinPoll {
    window: Duration,
}

impl SpinPoll {
    /// Default window in µs: longer than one PointMaze-setting chain job (~1.2 ms), so a worker
    /// or the dispatcher stays awake between the jobs of a running request.
    pub const DEFAULT_US: u64 = 2_000;
    /// Largest accepted window in µs (a longer poll is a busy core, not a faster hand-off).
    pub const MAX_US: u64 = 100_000;

    pub fn from_micros(us: u64) -> Self {
        Self {
            window: Duration::from_micros(us),
        }
    }

    pub fn window(&self) -> Duration {
        self.window
    }

    /// Calls `poll` until it returns `Some` (returned) or the window has passed since the call
    /// (`None`), yielding the thread between calls. With a zero window `poll` is not called.
    pub fn until<T, E>(
        &self,
        mut poll: impl FnMut() -> Result<Option<T>, E>,
    ) -> Result<Option<T>, E> {
        if self.window.is_zero() {
            return Ok(None);
        }
        let start = Instant::now();
        loop {
            if let Some(v) = poll()? {
                return Ok(Some(v));
            }
            if start.elapsed() >= self.window {
                return Ok(None);
            }
            std::thread::yield_now();
        }
    }
}

impl Default for SpinPoll {
    fn default() -> Self {
        Self::from_micros(Self::DEFAULT_US)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polls_until_a_value_or_the_window_and_not_at_all_when_off() {
        let mut calls = 0;
        let got: Result<Option<u32>, ()> = SpinPoll::from_micros(50_000).until(|| {
            calls += 1;
            Ok((calls == 3).then_some(7))
        });
        assert_eq!((got, calls), (Ok(Some(7)), 3));

        let start = Instant::now();
        let none: Result<Option<u32>, ()> = SpinPoll::from_micros(2_000).until(|| Ok(None));
        assert_eq!(none, Ok(None));
        assert!(start.elapsed() >= Duration::from_micros(2_000));

        let mut called = false;
        let off: Result<Option<u32>, ()> = SpinPoll::from_micros(0).until(|| {
            called = true;
            Ok(Some(1))
        });
        assert_eq!((off, called), (Ok(None), false));

        let err: Result<Option<u32>, &str> = SpinPoll::default().until(|| Err("gone"));
        assert_eq!(err, Err("gone"));
    }
}
