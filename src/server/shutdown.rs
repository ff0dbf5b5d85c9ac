//! Shutdown: the signal that starts it and the drain both servers wait on.
//!
//! On the signal the service marks itself not ready (`/readyz` 503, gRPC health
//! `NOT_SERVING`), both servers stop accepting connections and finish the requests they have,
//! whose jobs the pool runs to completion; then the worker threads are joined.

use tokio::sync::watch;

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

/// A one-shot broadcast "start draining" that any number of servers can wait on.
#[derive(Debug, Clone)]
pub struct Drain {
    tx: watch::Sender<bool>,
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
            tx: watch::channel(false).0,
        }
    }

    /// Start draining (idempotent).
    pub fn start(&self) {
        self.tx.send_replace(true);
    }

    /// A future that resolves once draining has started.
    pub fn signal(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut rx = self.tx.subscribe();
        async move {
            let _ = rx.wait_for(|started| *started).await;
        }
    }
}
