//! Shutdown: the signal that starts it and the drain both servers wait on.
//!
//! On the signal the service marks itself not ready (`/readyz` 503, gRPC health
//! `NOT_SERVING`) and the [`Drain`] starts: both servers stop accepting connections, close the
//! idle ones and those still sending a request head or the HTTP/2 preface, refuse request
//! bodies still arriving (their requests could not start a job any more), and finish the
//! requests whose jobs the pool runs. Whatever clients do, at `--drain-timeout-s` after the
//! signal every connection is closed, and the worker threads are joined for at most what is
//! left of that time: the process never outlives the drain timeout by waiting on a client.

use std::future::Future;
use std::pin::Pin;
use std::task::Context;
use std::time::Duration;

use tokio::sync::watch;
use tokio::time::Instant;

/// A future that resolves on SIGTERM (Unix) or Ctrl-C. The handlers are installed when this
/// is called (it must be called inside a tokio runtime), so a signal sent right after the call
/// is not lost.
pub fn terminate_signal() -> impl std::future::Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate());
    let ctrl_c = tokio::signal::ctrl_c();
    async move {
        #[cfg(unix)]
        let term = async move {
            match term {
                Ok(mut s) => {
                    s.recv().await;
                }
                Err(_) => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let term = std::future::pending::<()>();
        let ctrl_c = async move {
            if ctrl_c.await.is_err() {
                std::future::pending::<()>().await;
            }
        };
        tokio::select! {
            () = ctrl_c => {}
            () = term => {}
        }
    }
}

/// Where a drain stands; moves only forward.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Serving,
    Draining { deadline: Instant },
    Expired,
}

/// The drain both servers follow, broadcast to any number of waiters: it *starts* (stop
/// accepting, close idle and incomplete connections, refuse bodies still arriving, finish the
/// requests whose jobs are in flight), then its deadline *expires* (close every connection,
/// whatever its client is doing).
#[derive(Debug, Clone)]
pub struct Drain {
    tx: watch::Sender<Phase>,
}

impl Default for Drain {
    fn default() -> Self {
        Drain::new()
    }
}

impl Drain {
    /// Not started.
    pub fn new() -> Drain {
        Drain {
            tx: watch::channel(Phase::Serving).0,
        }
    }

    /// Start draining, to expire `timeout` from now (idempotent: a second call changes
    /// nothing). The caller calls [`Drain::expire`] at the deadline.
    pub fn start(&self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        self.tx.send_if_modified(|phase| {
            let serving = *phase == Phase::Serving;
            if serving {
                *phase = Phase::Draining { deadline };
            }
            serving
        });
    }

    /// The deadline has passed: close everything (idempotent).
    pub fn expire(&self) {
        self.tx.send_replace(Phase::Expired);
    }

    /// When the drain must be over: `None` before it starts.
    pub fn deadline(&self) -> Option<Instant> {
        match *self.tx.borrow() {
            Phase::Serving => None,
            Phase::Draining { deadline } => Some(deadline),
            Phase::Expired => Some(Instant::now()),
        }
    }

    /// [`Drain::signal`] to poll from inside a `poll_*` function.
    pub(crate) fn started_signal(&self) -> Signal {
        Signal::new(self.signal())
    }

    /// [`Drain::expired`] to poll from inside a `poll_*` function.
    pub(crate) fn expired_signal(&self) -> Signal {
        Signal::new(self.expired())
    }

    /// A future that resolves once draining has started.
    pub fn signal(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.tx.subscribe();
        async move {
            let _ = rx.wait_for(|phase| *phase != Phase::Serving).await;
        }
    }

    /// A future that resolves once the drain's deadline has passed.
    pub fn expired(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.tx.subscribe();
        async move {
            let _ = rx.wait_for(|phase| *phase == Phase::Expired).await;
        }
    }
}

/// A one-shot signal that a `poll_*` function (an IO type's, a body's) can poll as often as
/// it likes: once it has fired it stays fired, without polling the finished future again.
pub(crate) struct Signal {
    pending: Option<Pin<Box<dyn Future<Output = ()> + Send>>>,
}

impl std::fmt::Debug for Signal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Signal")
            .field("fired", &self.pending.is_none())
            .finish()
    }
}

impl Signal {
    fn new(future: impl Future<Output = ()> + Send + 'static) -> Signal {
        Signal {
            pending: Some(Box::pin(future)),
        }
    }

    /// Whether it has fired; if not, `cx` is woken when it does.
    pub(crate) fn poll_fired(&mut self, cx: &mut Context<'_>) -> bool {
        let Some(pending) = &mut self.pending else {
            return true;
        };
        if pending.as_mut().poll(cx).is_pending() {
            return false;
        }
        self.pending = None;
        true
    }
}
