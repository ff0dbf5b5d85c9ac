//! [`Clock`]: a job's start and its deadline, checked by every stage of the core (the edges'
//! loop cutting, the fit, the stations, the limit rows, each linearization, each QP through
//! the solver's time limit, the dense checks, the resampling; in the service also a map
//! picture's edges) so that a job past its deadline ends with [`Error::DeadlineExceeded`]
//! within a small part of a stage, not after it.

use std::time::Instant;

use crate::error::{Error, Result};

/// How many iterations of a stage's inner loop may pass between two deadline checks (a
/// check reads the monotonic clock: a few tens of nanoseconds, negligible at this stride).
pub(crate) const CHECK_EVERY: usize = 256;

/// Wall-clock since the job started, and its deadline.
#[derive(Debug, Clone, Copy)]
pub struct Clock {
    /// When the job started.
    start: Instant,
    /// When it must be abandoned.
    deadline: Option<Instant>,
}

impl Clock {
    /// A clock started now, with `deadline` (none: unbounded).
    pub fn new(deadline: Option<Instant>) -> Clock {
        Clock {
            start: Instant::now(),
            deadline,
        }
    }

    /// Milliseconds since the start.
    pub fn ms(&self) -> f64 {
        self.start.elapsed().as_secs_f64() * 1e3
    }

    /// Seconds left before the deadline (`None`: no deadline), or the deadline error.
    pub fn remaining_s(&self) -> Result<Option<f64>> {
        match self.deadline {
            None => Ok(None),
            Some(d) => {
                let now = Instant::now();
                if now >= d {
                    Err(self.exceeded())
                } else {
                    Ok(Some((d - now).as_secs_f64()))
                }
            }
        }
    }

    /// [`Error::DeadlineExceeded`] once the deadline has passed.
    pub fn check(&self) -> Result<()> {
        self.remaining_s().map(|_| ())
    }

    /// [`Clock::check`] on every [`CHECK_EVERY`]-th `i` of a loop.
    #[inline]
    pub(crate) fn check_every(&self, i: usize) -> Result<()> {
        if self.deadline.is_some() && i % CHECK_EVERY == 0 {
            self.check()
        } else {
            Ok(())
        }
    }

    /// The deadline error, as of now.
    pub fn exceeded(&self) -> Error {
        let limit = self
            .deadline
            .map(|d| (d - self.start).as_secs_f64() * 1e3)
            .unwrap_or(f64::INFINITY);
        Error::DeadlineExceeded {
            elapsed_ms: self.ms(),
            limit_ms: limit,
        }
    }
}
