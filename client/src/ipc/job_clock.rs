//! Worker-side timing of one job, reported in its [`ReplyHeader`].
//!
//! Why: the sampler sees a job's round trip only. The worker's own wall time separates compute
//! from the hand-offs around it, and its thread's CPU time against that wall time shows whether
//! the worker kept its core (on a 2-core machine a busy-polling party can share it).

use std::time::Instant;

use super::ReplyHeader;

/// Started when a worker begins a job; [`JobClock::stamp`] writes the elapsed times.
#[derive(Debug, Clone, Copy)]
pub struct JobClock {
    wall: Instant,
    cpu_ns: u64,
}

impl JobClock {
    pub fn start() -> Self {
        Self {
            wall: Instant::now(),
            cpu_ns: thread_cpu_ns(),
        }
    }

    /// Writes the wall time (`busy_ns`) and thread CPU time (`cpu_ns`) since [`JobClock::start`].
    pub fn stamp(&self, h: &mut ReplyHeader) {
        h.busy_ns = u64::try_from(self.wall.elapsed().as_nanos()).unwrap_or(u64::MAX);
        h.cpu_ns = thread_cpu_ns().saturating_sub(self.cpu_ns);
    }
}

/// CPU time of the calling thread in ns (0 if the clock is unavailable: the figure is
/// diagnostic, a job never fails for it).
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_THREAD_CPUTIME_ID needs nothing else.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn cpu_time_follows_work_and_not_sleep() {
        let clock = JobClock::start();
        std::thread::sleep(Duration::from_millis(30));
        let mut slept = ReplyHeader::default();
        clock.stamp(&mut slept);
        assert!(slept.busy_ns >= 30_000_000, "{slept:?}");
        assert!(slept.cpu_ns < slept.busy_ns / 2, "{slept:?}");

        let clock = JobClock::start();
        let spin_until = Instant::now() + Duration::from_millis(30);
        let mut x = 0u64;
        while Instant::now() < spin_until {
            x = std::hint::black_box(x.wrapping_add(1));
        }
        let mut worked = ReplyHeader::default();
        clock.stamp(&mut worked);
        assert!(worked.cpu_ns > 0, "{worked:?}");
        // CPU time cannot exceed wall time (1 ms for the two clocks' granularity).
        assert!(worked.cpu_ns <= worked.busy_ns + 1_000_000, "{worked:?}");
    }
}
